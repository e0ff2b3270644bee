"""marl-ems reproduce: the paper's sweeps, figures and report."""

from __future__ import annotations

import argparse

from marl_ems.cli.common import add_backend, add_verb


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``reproduce`` verb's sub-parser and arguments."""
    rp = add_verb(sub, "reproduce", "sweeps of both paper scenarios, figures and the report",
                  "Run the sweeps of both paper scenarios (baselines, oracle, shipped policies; CAV "
                  "penetration; the signal study), draw the figures and write the report "
                  "(OUT/index.md and OUT/index.html).",
                  ["marl-ems reproduce --quick",
                   "marl-ems reproduce --out report --results results --workers 4"])  # fmt: skip
    rp.add_argument("--quick", action="store_true", help="one seed, a few settings (CI)")
    rp.add_argument("--out", default="report", help="report folder: index.md, index.html, figures")
    rp.add_argument("--results", default="results", help="folder the sweeps' rows are written to")
    rp.add_argument("--workers", type=int, default=2, help="processes, one SUMO each")
    add_backend(rp)
    return rp


def run(args: argparse.Namespace) -> int:
    import time

    from marl_ems.reproduce import reproduce

    t = time.perf_counter()
    path = reproduce(quick=args.quick, out=args.out, results=args.results, workers=args.workers,
                     backend=args.backend, address=args.address)  # fmt: skip
    print(f"report: {path} and {path.with_suffix('.html')}")
    print(f"wall time {time.perf_counter() - t:.1f} s")
    return 0
