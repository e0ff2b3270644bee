"""marl-ems rollout: one episode in SUMO with one controller, and its summary."""

from __future__ import annotations

import argparse
import math

from marl_ems.cli.common import STRICT_HELP, add_verb, finite_float, overrides_from
from marl_ems.config import load_scenario

ROLLOUT_CONTROLLERS = "idle, shockwave, platoon_split, hold:T, rl:PATH, py:MODULE:CLASS"


def _fmt(t: float) -> str:
    return "never" if math.isnan(t) else f"{t:6.1f} s"


def _placement_note(args: argparse.Namespace, cfg) -> str:
    """Where rollout's start came from: the flags, or the scenario's start.x_a / start.d."""
    unset = [k for k in ("x_a", "d") if getattr(args, k) is None]
    if not unset:
        return "placed as asked"

    def value(k: str) -> str:
        v = getattr(cfg.start, k)
        if isinstance(v, tuple | list):  # a [low, high] range: each episode draws one
            return f"start.{k} drawn from [{v[0]:g}, {v[1]:g}]"
        return f"start.{k} = {v:g}"

    flags = " and ".join(f"--{k.replace('_', '-')}" for k in unset)
    return f"the scenario's defaults: {', '.join(map(value, unset))}; choose with {flags}"


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``rollout`` verb's sub-parser and arguments."""
    r = add_verb(sub, "rollout", "run one episode and print a summary",
                 "Run one episode in SUMO with one controller and print when each tracked vehicle "
                 "passes each intersection, the steps, collisions and reward.",
                 ["marl-ems rollout --scenario paper_1x1 --x-a 1 --d 16 --controller shockwave",
                  "marl-ems rollout --scenario paper_1x2 --controller rl:train/policies/paper_1x2"])  # fmt: skip
    r.add_argument("--scenario", default="paper_1x2",
                   help="name (paper_1x1, paper_1x2, paper_1x2_signals, ...) or YAML path")  # fmt: skip
    r.add_argument("--x-a", type=finite_float, default=None,
                   help="CAV start, m upstream of stop line 1 (negative: downstream); "
                   "default: the scenario's start.x_a")  # fmt: skip
    r.add_argument("--d", type=finite_float, default=None,
                   help="EMS vehicle start, m upstream of stop line 1; default: the scenario's "
                   "start.d")  # fmt: skip
    r.add_argument("--controller", default="idle",
                   help="idle | shockwave | platoon_split | hold:T | rl:PATH | py:MODULE:CLASS "
                   "(the oracle is analytic: marl-ems evaluate)")  # fmt: skip
    r.add_argument("--controllers", dest="controller", default=argparse.SUPPRESS,
                   metavar="CONTROLLER", help="the same as --controller (evaluate's name)")  # fmt: skip
    r.add_argument("--seed", type=int, default=0,
                   help="episode seed (SUMO's --seed is derived from it and printed)")  # fmt: skip
    r.add_argument("--backend", choices=("libsumo", "traci"), default="libsumo",
                   help="libsumo: SUMO inside this process; traci: SUMO as a subprocess over a "
                   "socket")  # fmt: skip
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key (sim.horizon=600)")  # fmt: skip
    r.add_argument("--strict", action="store_true", help=STRICT_HELP)
    return r


def run(args: argparse.Namespace) -> int:
    from marl_ems.controllers import make_controller
    from marl_ems.env.corridor import EmsCorridorEnv
    from marl_ems.episodes import ANALYTIC
    from marl_ems.metrics import passage_times
    from marl_ems.rollout import run_episode

    if args.controller in ANALYTIC:
        raise ValueError(
            f"rollout runs one controller in SUMO: {ROLLOUT_CONTROLLERS}; '{args.controller}' is "
            "analytic (travel times from the shockwave model, no simulation): get its rows with "
            f"marl-ems evaluate --controllers {args.controller},idle,shockwave"
        )
    cfg = load_scenario(args.scenario, overrides_from(args.set))
    policies = None
    if args.controller.startswith("rl:"):  # checked against this scenario before SUMO starts
        from marl_ems.policy import check_bundle_fits, load_bundle

        policies = {args.controller: load_bundle(args.controller[3:])}
        check_bundle_fits(policies[args.controller][1], cfg, args.controller[3:], args.strict)
    controller = make_controller(args.controller, policies)
    env = EmsCorridorEnv(cfg, record=True, backend=args.backend)
    try:
        res = run_episode(
            env, controller, seed=args.seed, x_a=args.x_a, d=args.d, label=args.controller
        )
    finally:
        env.close()
    rec = res.record
    print(
        f"scenario {cfg.name}  controller {controller.name}  seed {args.seed}  "
        f"SUMO --seed {rec.meta['sumo_seed']}"
    )
    print(f"x_a = {rec.meta['x_a'][0]:g} m   d = {rec.meta['d']:g} m   "
          f"({_placement_note(args, cfg)})")  # fmt: skip
    for vid in rec.tracks:
        times = passage_times(rec, vid)
        cols = "   ".join(f"int {k + 1}: {_fmt(t)}" for k, t in enumerate(times))
        print(f"  {vid:6s} enters the road after  {cols}")
    end = "all passed" if res.terminated else "horizon reached"
    print(
        f"steps {res.steps} ({end})   collisions {len(rec.collisions)}   "
        f"reward {sum(res.total_reward.values()):.1f}   wall {res.wall_s * 1000:.0f} ms"
    )
    return 0
