"""``rada params``: the parameter table of a parameter set, as text or JSON."""

from __future__ import annotations

import argparse

from app import argtypes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--params``, ``--rod-inertia``, ``--json``."""
    argtypes.add_params_arguments(parser)
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    """Print the table; returns 0."""
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params, args.rod_inertia)
    rows = p.table()
    if args.json:
        argtypes.print_json({n: {"value": v, "unit": u, "source": s} for n, v, u, s in rows})
        return 0
    w = max(len(r[0]) for r in rows)
    print(f"RADA parameters, set {p.name} (rod inertia: {p.rod_inertia})")
    for n, v, u, s in rows:
        val = f"{v:.6g}" if isinstance(v, float) else str(v)
        print(f"  {n.ljust(w)}  {val:>14}  {u:<18} {s}")
    return 0
