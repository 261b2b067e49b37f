"""Telemetry decode rate: ``decode`` + sequencing + link statistics, one thread.

Encodes N telemetry datagrams, then times what the receiving thread does with each one
(``decode``, the local clock, ``LinkMonitor.packet``). The anchor, measured in the same run on
the same bytes, is the raw ``struct.Struct.unpack`` of the whole datagram: the floor any
``struct``-based decoder stands on. The requirement is >= 1000 packets/s (10x the telemetry
rate); the ratio shows how much of the time the checks and objects cost over the bare unpack.

Usage: ``python bench/telemetry_decode.py [--n N] [--repeats R] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.telemetry import (  # noqa: E402
    TELEMETRY_FIELDS, Controller, Flag, LinkMonitor, Telemetry, decode, encode_telemetry)

REQUIRED_PER_S = 1000.0


def make_datagrams(n: int) -> list[bytes]:
    """``n`` distinct, valid telemetry datagrams with consecutive sequence numbers."""
    out = []
    for k in range(n):
        s = 1e-3 * (k % 997)
        out.append(encode_telemetry(Telemetry(
            y=[0.01 * s, -0.02 * s, s, 0.35, -0.1], positions=[s, -s],
            U=[10.0 + s, -20.0, 3.0, 100.0 * s, -7.0],
            motors=[15000.0 + k % 100, 15000.0, 15000.0, 15000.0, 6656.0, -6656.0, 0.0, 1.0],
            refs=[0.0, 0.0, 0.0, 0.35, 0.0], batteries=[11.5, 12.25],
            controller=Controller.LQG, flags=Flag.ARMED, last_command_seq=k // 5, seq=k,
            timestamp=0.01 * k)))
    return out


def time_decode(datagrams: list[bytes]) -> float:
    """Seconds to decode and sequence all datagrams, as the receiving thread does."""
    mon = LinkMonitor()
    clock = time.monotonic
    t0 = time.perf_counter()
    for d in datagrams:
        p = decode(d)
        mon.packet(p.seq, p.timestamp, clock())
    dt = time.perf_counter() - t0
    if mon.sequencer.accepted != len(datagrams):
        raise RuntimeError("benchmark datagrams were not all accepted")
    return dt


def time_anchor(datagrams: list[bytes]) -> float:
    """Seconds for the bare ``struct`` unpack of the same bytes (all fields and the CRC)."""
    unpack = struct.Struct("<" + "".join(f[1] for f in TELEMETRY_FIELDS) + "I").unpack
    t0 = time.perf_counter()
    for d in datagrams:
        unpack(d)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="datagrams (default 20000)")
    ap.add_argument("--repeats", type=int, default=3, help="best of R runs (default 3)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.n < 1 or args.repeats < 1:
        print("telemetry_decode: --n and --repeats must be >= 1", file=sys.stderr)
        return 2
    data = make_datagrams(args.n)
    dec = anchor = float("inf")
    for _ in range(args.repeats):  # interleaved, so both see the same machine load
        dec = min(dec, time_decode(data))
        anchor = min(anchor, time_anchor(data))
    decode_per_s = args.n / dec
    anchor_per_s = args.n / anchor
    ratio = decode_per_s / anchor_per_s
    if args.json:
        print(json.dumps({"decode_per_s": decode_per_s, "anchor_unpack_per_s": anchor_per_s,
                          "ratio": ratio}))
    else:
        ok = "ok" if decode_per_s >= REQUIRED_PER_S else "TOO SLOW"
        print(f"telemetry decode + sequencing: {decode_per_s:,.0f} packets/s "
              f"({1e6 / decode_per_s:.1f} us/packet, {args.n} packets, best of {args.repeats})")
        print(f"anchor, struct.unpack of the same bytes: {anchor_per_s:,.0f} packets/s "
              f"({1e6 / anchor_per_s:.2f} us/packet)")
        print(f"ratio decode / anchor: {ratio:.3f}")
        print(f"requirement >= {REQUIRED_PER_S:,.0f} packets/s: {ok}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
