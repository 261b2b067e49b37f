"""The link's cost per packet, keyed (HMAC-SHA256 tag) against unkeyed (CRC32), in Python and C.

Python (the console and the emulator): ``Endpoint.seal`` of a telemetry packet and of a command
(encoding, session binding, trailer), and ``Endpoint.open`` + ``LinkMonitor.record`` of each
(decoding every check, the tag or CRC, the session binding, sequencing, counting): what a
receiving thread does per datagram. The datagrams are consecutive packets of one session, so
every one is accepted. C (the robot, ``static/c/rada_link.c`` built with ``-O2``):
``rada_telemetry_encode`` and ``rada_packet_decode`` (``bench/link_bench.c``; skipped without
a C compiler).

Best of ``--repeats`` runs of ``--n`` packets each, microseconds per packet (CPU time in C).

Usage: ``python bench/link.py [--n N] [--repeats R] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

from app.link.auth import Endpoint
from app.link.protocol import KEY_SIZE, CommandPacket, Flag, PacketType, Telemetry
from app.link.stats import LinkMonitor

KEY = bytes(range(KEY_SIZE))


def telemetry(k: int) -> Telemetry:
    return Telemetry(y=[0.01, -0.02, 0.5, 0.3, -0.1], positions=[1.0 + k * 1e-3, -2.0],
                     U=[10.0, -20.0, 3.0, 100.0, -7.0], motors=[15000.0] * 4 + [6000.0] * 4,
                     refs=[0.0, 0.0, 0.5, 0.3, 0.0], batteries=[14.8, 7.4], controller="lqg",
                     flags=Flag.ARMED, last_command_seq=k, timestamp=0.01 * k)


def command(k: int) -> CommandPacket:
    return CommandPacket(0.5, 0.3, -0.1, heartbeat=k, seq=k, timestamp=0.01 * k)


def python_costs(key: bytes | None, n: int) -> dict[str, float]:
    """Microseconds per packet, one run: seal and open of telemetry and commands."""
    out: dict[str, float] = {}
    for name, receives, make in (("telemetry", PacketType.TELEMETRY, telemetry),
                                 ("command", PacketType.COMMAND, command)):
        packets = [make(k) for k in range(n)]
        still = lambda: 0.0  # noqa: E731  (one instant: the cost, not the age, is measured)
        sender = Endpoint(PacketType.COMMAND if receives is PacketType.TELEMETRY
                          else PacketType.TELEMETRY, key, clock=still)
        receiver = Endpoint(receives, key, clock=still)
        # as after one exchange: the first datagram echoes the receiver's challenge
        sender.peer_challenge = receiver.my_challenge
        t0 = time.perf_counter()
        datagrams = [sender.seal(p, k) for k, p in enumerate(packets)]
        seal = time.perf_counter() - t0
        mon = LinkMonitor()
        t0 = time.perf_counter()
        for i, d in enumerate(datagrams):
            mon.record(receiver.open(d), 0.01 * i)
        opened = time.perf_counter() - t0
        if mon.accepted != n:
            raise RuntimeError(f"{name}: {mon.accepted} of {n} accepted: {mon.dropped}")
        out[f"{name}_seal_us"] = 1e6 * seal / n
        out[f"{name}_open_us"] = 1e6 * opened / n
    return out


def best_python_costs(n: int, repeats: int) -> dict[str, dict[str, float]]:
    """The best of ``repeats`` runs, keyed and unkeyed runs alternating (a shared machine's
    load then weighs on both alike)."""
    best: dict[str, dict[str, float]] = {"unkeyed": {}, "keyed": {}}
    for _ in range(repeats):
        for label, key in (("unkeyed", None), ("keyed", KEY)):
            for k, v in python_costs(key, n).items():
                best[label][k] = min(v, best[label].get(k, float("inf")))
    return best


def c_costs(key: bytes | None, n: int, repeats: int, folder: Path) -> dict[str, float] | None:
    """Microseconds per packet of the C robot: telemetry encode, command decode."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    exe = folder / "link_bench"
    if not exe.exists():
        subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-I",
                        str(ROOT / "static" / "c"), "-o", str(exe), str(ROOT / "bench" /
                        "link_bench.c"), str(ROOT / "static" / "c" / "rada_link.c"), "-lm"],
                       check=True)
    datagram = Endpoint(PacketType.TELEMETRY, key).seal(command(1))
    enc = dec = float("inf")
    for _ in range(repeats):
        r = subprocess.run([str(exe), key.hex() if key else "-", datagram.hex(), str(n)],
                           capture_output=True, text=True, check=True)
        _, e, _, d = r.stdout.split()
        enc, dec = min(enc, float(e)), min(dec, float(d))
    return {"telemetry_encode_us": enc / 1e3, "command_decode_us": dec / 1e3}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="packets per run (default 20000)")
    ap.add_argument("--repeats", type=int, default=5, help="runs; the best counts (default 5)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    result: dict = {}
    py = best_python_costs(args.n, args.repeats)
    with tempfile.TemporaryDirectory() as d:
        for label, key in (("unkeyed", None), ("keyed", KEY)):
            result[label] = {"python": py[label],
                             "c": c_costs(key, max(args.n, 200000), args.repeats, Path(d))}
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"per packet [us], best of {args.repeats} x {args.n} (C: x {max(args.n, 200000)})")
    for label in ("unkeyed", "keyed"):
        py, c = result[label]["python"], result[label]["c"]
        print(f"  {label:8s} Python: telemetry seal {py['telemetry_seal_us']:.1f}, open "
              f"{py['telemetry_open_us']:.1f}; command seal {py['command_seal_us']:.1f}, open "
              f"{py['command_open_us']:.1f}")
        if c is not None:
            print(f"  {'':8s} C: telemetry encode {c['telemetry_encode_us']:.2f}, command "
                  f"decode {c['command_decode_us']:.2f}")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
