"""Benchmarks that print figures (never timed tests); what ``marl-ems bench`` calls.

``bench_env`` (marl_ems.bench.env): env steps/s over 600-step episodes next to raw libsumo
stepping of the same generated scenario and start state, measured in the same process, and the
env's reset time; ``bench_penetration`` there too: several CAVs against one.
``bench_signals`` (marl_ems.bench.signals): the step cost of the signal agents.
``bench_soak`` (marl_ems.bench.soak): memory and processes over many episodes (one env, then
the evaluate pool).
``bench_sweep`` (marl_ems.bench.sweep): the default sweep's wall time, on the local pool and
(``backend="ray"``) on Ray.
``bench_train`` (marl_ems.bench.train): training env-steps/s against raw libsumo stepping.
``bench_rllib`` (marl_ems.bench.ray): RLlib against the project's rollout workers.

marl_ems.bench.ray is the only one that imports Ray: ``bench_rllib`` is looked up from it when
first asked for (``from marl_ems.bench import bench_rllib``), so importing this package does
not import Ray.
"""

from __future__ import annotations

from typing import Any

from marl_ems.bench.env import bench_env, bench_penetration
from marl_ems.bench.raw import check_rounds
from marl_ems.bench.signals import TARGET_OVERHEAD_PCT, bench_signals
from marl_ems.bench.soak import bench_soak, growth, process_counts, rss_mb
from marl_ems.bench.sweep import bench_sweep
from marl_ems.bench.timing import tree_cpu_s
from marl_ems.bench.train import (
    TARGET_LOOP_X_RAW,
    TARGET_REST_US,
    TARGET_UPDATE_S,
    bench_train,
)

# Names of marl_ems.bench.ray, imported (with Ray) only when asked for.
_RAY_NAMES = ("bench_rllib", "bench_rllib_train", "bench_sb3", "step_breakdown")


def __getattr__(name: str) -> Any:
    if name in _RAY_NAMES:
        from marl_ems.bench import ray as ray_bench

        return getattr(ray_bench, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_RAY_NAMES})


__all__ = [
    "TARGET_LOOP_X_RAW",
    "TARGET_OVERHEAD_PCT",
    "TARGET_REST_US",
    "TARGET_UPDATE_S",
    "bench_env",
    "bench_penetration",
    "bench_signals",
    "bench_soak",
    "bench_sweep",
    "bench_train",
    "check_rounds",
    "growth",
    "process_counts",
    "rss_mb",
    "tree_cpu_s",
]
