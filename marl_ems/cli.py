"""The marl-ems command line: each verb (rollout, evaluate, train, ...) calls one library
function; build_parser() is also what the docs' CLI reference is generated from."""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import os
import sys
import traceback
import warnings
from collections.abc import Sequence

from marl_ems.config import load_scenario, parse_override
from marl_ems.errors import MarlEmsWarning


def _overrides(items: Sequence[str] | None) -> dict:
    return dict(parse_override(s) for s in (items or []))


def _fmt(t: float) -> str:
    return "never" if math.isnan(t) else f"{t:6.1f} s"


def finite_float(text: str) -> float:
    """argparse type: a finite number (float() alone takes 'nan' and 'inf')."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid float value: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


ROLLOUT_CONTROLLERS = "idle, shockwave, platoon_split, hold:T, rl:PATH, py:MODULE:CLASS"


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


def cmd_rollout(args: argparse.Namespace) -> int:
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
    cfg = load_scenario(args.scenario, _overrides(args.set))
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


def cmd_evaluate(args: argparse.Namespace) -> int:
    import time

    from marl_ems.evaluate import backend_session
    from marl_ems.results import sweep_summary

    record: str | list[int] = args.record
    if args.record not in ("none", "all"):
        try:
            record = [int(i) for i in args.record.split(",")]
        except ValueError:
            raise ValueError(
                f"--record takes none, all or setting indices like 0,13; got {args.record!r}"
            ) from None
    t = time.perf_counter()
    kwargs = dict(grid=args.grid, seeds=args.seeds, workers=args.workers, out=args.out,
                  record=record, overrides=_overrides(args.set), strict=args.strict,
                  backend=args.backend, address=args.address)  # fmt: skip
    if args.signal_controllers:
        kwargs["signal_controllers"] = args.signal_controllers.split(",")
    controllers = args.controllers.split(",")
    with backend_session(args.backend, args.address, args.workers):  # Ray starts once
        paths = _evaluate_scenarios(args, controllers, kwargs)
    for path in paths:
        print(f"{path}  ({path.parent / 'manifest.json'})")
        print(sweep_summary(path))
    print(f"wall {time.perf_counter() - t:.1f} s")
    return 0


def _evaluate_scenarios(args: argparse.Namespace, controllers: list[str], kwargs: dict) -> list:
    from marl_ems.evaluate import evaluate, evaluate_penetration

    paths = []
    for scenario in args.scenario.split(","):
        if args.penetration:
            try:
                rates = [finite_float(v) for v in args.penetration.split(",")]
            except argparse.ArgumentTypeError as e:
                raise ValueError(f"--penetration: {e}") from None
            paths += evaluate_penetration(
                scenario, controllers, rates, max_cavs=args.max_cavs, **kwargs
            )
        else:
            paths.append(evaluate(scenario, controllers, **kwargs))
    return paths


def _run_backend(run: str, asked: str) -> str:
    """The backend a run folder was trained with (run.json's ``backend``; sb3 before it was
    recorded): --resume continues with it whatever --backend says."""
    import json
    from pathlib import Path

    try:
        meta = json.loads((Path(run) / "run.json").read_text())
    except (OSError, ValueError):
        return asked  # train() names what is wrong with the folder
    return str(meta.get("backend", "sb3")) if isinstance(meta, dict) else asked


def _check_resume_flags(args: argparse.Namespace) -> None:
    """--resume continues a run with the config of its run.json (as tune --resume does its
    search.json): a flag that would change it is refused in one line; --total-steps N is
    the one that may, extending the run to N steps (recorded in run.json)."""
    import shlex
    from pathlib import Path

    given = [f"{flag} {shlex.quote(str(v))}" for flag, v in (
        ("--config", args.config), ("--scenario", args.scenario), ("--workers", args.workers),
        ("--seed", args.seed)) if v is not None]  # fmt: skip
    given += [f"--set {shlex.quote(s)}" for s in args.set or []]
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        given.append(f"--out {shlex.quote(args.out)}")
    if given:
        raise ValueError(f"a resumed run keeps the config of its run.json: drop "
                         f"{', '.join(given)} (--total-steps N extends the run to N steps)")  # fmt: skip


def cmd_train(args: argparse.Namespace) -> int:
    from marl_ems.config import check_value
    from marl_ems.trainers.run import RunComplete
    from marl_ems.trainers.config import TrainConfig, default_train_config_path, load_train_config
    from marl_ems.trainers.sb3 import train

    backend = args.backend or "sb3"
    if args.resume:
        _check_resume_flags(args)
        backend = _run_backend(args.resume, backend)
        if args.backend is not None and args.backend != backend:
            raise ValueError(f"{args.resume} was trained with --backend {backend}: a resumed run "
                             f"keeps its backend; drop --backend {args.backend}")  # fmt: skip
    if backend == "rllib":
        from marl_ems.trainers.rllib import HASH_SEED  # noqa: F811
        from marl_ems.trainers.rllib import train_rllib as train

        if os.environ.get("PYTHONHASHSEED") != HASH_SEED:
            # RLlib iterates sets of module ids, whose order follows the string hash seed: with
            # several policies, one training seed gives the same weights only under one hash
            # seed. Start over in a process that has it (this process has run nothing yet).
            env = {**os.environ, "PYTHONHASHSEED": HASH_SEED}
            argv = [sys.executable, "-m", "marl_ems.cli", *sys.argv[1:]]
            os.execve(sys.executable, argv, env)

        train = functools.partial(train, address=args.address)
    if args.resume:
        if args.total_steps is not None:  # the run extended (or shortened) to N steps
            from marl_ems.trainers.run import set_total_steps

            set_total_steps(args.resume, check_value(TrainConfig, "total_steps",
                                                     args.total_steps, "--total-steps"))  # fmt: skip
        try:
            bundle = train(None, args.resume, resume=True)
        except RunComplete as e:
            print(f"marl-ems: {e}")
            _print_bundles(min(e.run.glob("policy*/SHA256SUMS")).parent)
            return 0
        _print_bundles(bundle)
        return 0
    if not args.out:
        raise ValueError("--out runs/NAME is required (or --resume runs/NAME)")
    over = _overrides(args.set)
    for key, val in (
        ("total_steps", args.total_steps),
        ("workers", args.workers),
        ("seed", args.seed),
    ):
        if val is not None:  # checked here, so an error names the flag, not the config file
            over[key] = check_value(TrainConfig, key, val, f"--{key.replace('_', '-')}")
    if args.scenario:
        over["scenario"] = args.scenario
    path = args.config or default_train_config_path(args.scenario or "paper_1x2")
    tcfg = load_train_config(path, over)
    try:
        bundle = train(tcfg, args.out)
    except KeyboardInterrupt as e:
        from pathlib import Path

        saved = any((Path(args.out) / "checkpoints").glob("*"))
        where = (f"checkpoint saved in {args.out}/checkpoints" if saved
                 else "before the first checkpoint (--resume starts it over)")  # fmt: skip
        print(f"interrupted{_by(e)}: {where}; run.json says interrupted; resume with "
              f"marl-ems train --resume {args.out}", file=sys.stderr)  # fmt: skip
        return _interrupted_status(e)
    _print_bundles(bundle)
    return 0


def _print_bundles(bundle) -> None:
    """The run's bundle and its other kinds' beside it (policy_tls/ next to policy/)."""
    from pathlib import Path

    bundle = Path(bundle)
    print(f"policy bundle: {bundle}")
    for other in sorted(bundle.parent.glob(f"{bundle.name}_*")):
        if (other / "SHA256SUMS").exists():
            print(f"policy bundle ({other.name[len(bundle.name) + 1 :]}): {other}")


def cmd_reproduce(args: argparse.Namespace) -> int:
    import time

    from marl_ems.analysis.report import reproduce

    t = time.perf_counter()
    path = reproduce(quick=args.quick, out=args.out, results=args.results, workers=args.workers,
                     backend=args.backend, address=args.address)  # fmt: skip
    print(f"report: {path} and {path.with_suffix('.html')}")
    print(f"wall time {time.perf_counter() - t:.1f} s")
    return 0


def cmd_audit(args: argparse.Namespace) -> int:
    from marl_ems.audit import audit, summary_lines

    def floats(text: str, what: str) -> list[float]:
        try:
            return [float(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"{what} takes numbers separated by commas, got {text!r}") from None

    res = audit(
        args.config, controllers=[c for c in (args.controllers or "").split(",") if c.strip()],
        holds=floats(args.holds, "--holds"), settings=args.grid, seeds=args.seeds,
        gammas=floats(args.gammas, "--gammas") if args.gammas else None, out=args.out,
        workers=args.workers, search=args.search_weights, search_kind=args.kind,
        tolerance=args.tolerance, overrides=_overrides(args.set),
    )  # fmt: skip
    print("\n".join(summary_lines(res)))
    return 0


def cmd_clone(args: argparse.Namespace) -> int:
    from marl_ems.trainers.warm_start import clone

    path = clone(args.config, args.controller, args.out, overrides=_overrides(args.set),
                 seed=args.seed)  # fmt: skip
    print(f"{path}  (a behaviour clone of {args.controller}: give it as init_policy)")
    return 0


def _add_clone(sub) -> None:
    c = _verb(sub, "clone", "a policy bundle that imitates a controller, to start PPO from",
              "Behaviour cloning for a warm start: run the controller once in every queue slot "
              "setting of a training config's start ranges and fit the config's policy network "
              "to its actions (braking, or no command as full acceleration, which SUMO caps by "
              "its safe speed). The bundle is an init_policy for that config, not a result.",
              ["marl-ems clone --config train/configs/paper_1x1_travel_time.yaml "
               "--controller hold:30 --out train/warm/paper_1x1_hold30"])  # fmt: skip
    c.add_argument("--config", required=True, help="training YAML (scenario, observation, network)")
    c.add_argument("--controller", default="hold:30", help="the controller to imitate")
    c.add_argument("--out", required=True, help="bundle folder to write")
    c.add_argument("--seed", type=int, default=0, help="SUMO and torch seed")
    c.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a training key (scenario_overrides.agents.elapsed=true)")  # fmt: skip
    c.set_defaults(func=cmd_clone)


def _add_audit(sub) -> None:
    a = _verb(sub, "audit", "where a training config's reward has its optimum, before training",
              "Run the hold:T family (brake for the EMS vehicle at most T s) with idle, shockwave "
              "and any controllers given, under a training config's scenario, and record each "
              "episode's metrics and discounted reward components. Then say, per setting, "
              "which controller the config's reward prefers and which the selection criterion "
              "(EMS within tolerance of shockwave, then CAV time) prefers, and where the "
              "reward's per-setting optimum lands; --search-weights scores a grid of weights.",
              ["marl-ems audit --config train/configs/paper_1x2.yaml --out runs/audit/1x2",
               "marl-ems audit --config train/configs/paper_1x1.yaml --search-weights "
               "--gammas 0.99,0.999 --grid held_out --out runs/audit/1x1"])  # fmt: skip
    a.add_argument("--config", required=True, help="training YAML whose reward is audited")
    a.add_argument("--out", default="runs/audit", help="audit folder (resumed if it exists)")
    a.add_argument("--holds", default="4,6,8,10,12,14,17,20,30",
                   help="T values (s) of the hold:T family")  # fmt: skip
    a.add_argument("--controllers", default=None,
                   help="more controllers, comma-separated (rl:PATH, py:MODULE:CLASS, ...)")  # fmt: skip
    a.add_argument("--grid", default="default",
                   help="default (the scenario's grid), held_out, test, train (every queue-slot "
                   "pair of the config's start ranges) or 'x_a,d;x_a,d'")  # fmt: skip
    a.add_argument("--seeds", type=int, default=5, help="seeds per setting and controller")
    a.add_argument("--gammas", default=None,
                   help="discounts to score, comma-separated (default: the config's ppo.gamma)")  # fmt: skip
    a.add_argument("--search-weights", action="store_true",
                   help="score every weight vector of the kind's grid at every gamma")  # fmt: skip
    a.add_argument("--kind", choices=("paper", "fork", "travel_time"), default=None,
                   help="reward kind of --search-weights (default: the config's)")  # fmt: skip
    a.add_argument("--tolerance", type=float, default=None,
                   help="EMS tolerance of the criterion, a fraction of shockwave's time "
                   "(default: the claim's 0.01)")  # fmt: skip
    a.add_argument("--workers", type=int, default=2, help="processes, one SUMO each")
    a.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a training key (scenario_overrides.reward.nu2=0.3)")  # fmt: skip
    a.set_defaults(func=cmd_audit)


def cmd_tune(args: argparse.Namespace) -> int:
    from marl_ems.trainers.tune import collect, rerank, run_search

    if args.collect:
        if not args.out:
            raise ValueError("--collect needs --out DIR, the search folder")
        print(f"trials: {collect(args.out)}")
        return 0
    if args.rerank:
        if not args.out:
            raise ValueError("--rerank needs --out DIR, the search folder")
        print(f"reranked: {rerank(args.out)}")
        return 0

    csv_path = run_search(args.config, out=args.out, address=args.address, resume=args.resume,
                          overrides=_overrides(args.set))  # fmt: skip
    print(f"trials: {csv_path}")
    return 0


def cmd_card(args: argparse.Namespace) -> int:
    from pathlib import Path

    from marl_ems.analysis.model_card import write_model_card

    notes = Path(args.notes).read_text() if args.notes else ""
    path = write_model_card(args.policy, seeds=args.seeds, workers=args.workers, notes=notes,
                            search=args.search, seed_search=args.seed_search)  # fmt: skip
    print(path.read_text())
    return 0


def cmd_timespace(args: argparse.Namespace) -> int:
    from marl_ems.analysis.report import timespace

    paths = timespace(args.scenario, args.x_a, args.d, args.controllers.split(","), args.out)
    print("\n".join(str(p) for p in paths))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from marl_ems.bench import bench_env, bench_sweep, bench_train

    if args.soak is not None:
        from marl_ems.bench import bench_soak

        bench_soak(args.scenario, n=args.soak, workers=args.workers)
    elif args.penetration:
        from marl_ems.bench import bench_penetration

        bench_penetration(args.scenario, rate=args.penetration, episodes=args.episodes)
    elif args.train and args.backend == "rllib":
        from marl_ems.bench_rllib import bench_rllib

        bench_rllib(args.scenario, steps=args.steps, samplers=args.samplers,
                    overrides=_overrides(args.set))  # fmt: skip
    elif args.train:
        if args.backend != "local":
            raise ValueError("bench --train takes --backend rllib (or none: the project's own)")
        bench_train(args.scenario, steps=args.steps, workers=args.workers,
                    overrides=_overrides(args.set))  # fmt: skip
    elif args.backend == "rllib":
        raise ValueError("--backend rllib goes with bench --train")
    elif args.sweep:
        bench_sweep(args.scenario, seeds=args.seeds, workers=args.workers, backend=args.backend,
                    address=args.address)  # fmt: skip
    elif args.backend != "local" or args.address:
        raise ValueError("--backend and --address go with bench --sweep")
    elif load_scenario(args.scenario).signals.agents:
        from marl_ems.bench_signals import bench_signals

        bench_signals(args.scenario, episodes=args.episodes)  # with and without signal agents
    else:
        bench_env(args.scenario, episodes=args.episodes)
    return 0


STRICT_HELP = "refuse a policy trained on another scenario (default: warn)"

DESCRIPTION = (
    "CAVs (and traffic signals) learning to clear a corridor for an emergency vehicle, in "
    "real SUMO: run one episode, sweep controllers over start settings, train and tune "
    "policies, write model cards and reproduce the paper's figures."
)

EPILOG = """examples:
  marl-ems rollout --scenario paper_1x1 --x-a 1 --d 16 --controller shockwave
  marl-ems evaluate --scenario paper_1x2 --controllers idle,shockwave,oracle --seeds 5
  marl-ems train --scenario paper_1x2 --seed 0 --out runs/paper_1x2_s0
  marl-ems reproduce --quick

'marl-ems COMMAND --help' shows each command's options and examples."""


class HelpFormatter(argparse.HelpFormatter):
    """Descriptions wrapped, examples (text with line breaks) as written; each option's default
    after its help, except for flags, options without one and helps that say their own."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (
            action.option_strings
            and action.nargs != 0
            and action.default not in (None, "")
            and action.default is not argparse.SUPPRESS
            and "(default" not in text
            and "default:" not in text
        ):
            text += " (default: %(default)s)"
        return text


class ArgumentParser(argparse.ArgumentParser):
    """argparse's, with HelpFormatter for the parser and every verb's sub-parser."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def _verb(sub, name: str, help: str, description: str, examples: Sequence[str]):
    """A verb's sub-parser: its line in the command list, its description and examples."""
    epilog = "\n".join(["example:" if len(examples) == 1 else "examples:",
                        *(f"  {e}" for e in examples)])  # fmt: skip
    return sub.add_parser(name, help=help, description=description, epilog=epilog)


BACKEND_HELP = ("local: a pool of --workers processes, one SUMO each; ray: a Ray task per "
                "episode (the [ray] extra)")  # fmt: skip


def _add_backend(parser: argparse.ArgumentParser, help: str = BACKEND_HELP) -> None:
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help=help)
    parser.add_argument("--address", default=None,
                        help="with --backend ray: Ray cluster (auto | HOST:PORT); default: a "
                        "local Ray with --workers CPUs")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    from marl_ems import __version__
    from marl_ems.versions import SUMO_VERSION

    p = ArgumentParser(prog="marl-ems", description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("--version", action="version",
                   version=f"%(prog)s {__version__} (SUMO {SUMO_VERSION})",
                   help="print the version of marl-ems (and of the SUMO it pins) and exit")  # fmt: skip
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an error (also MARL_EMS_DEBUG=1)")  # fmt: skip
    sub = p.add_subparsers(title="commands", dest="command", required=True, metavar="COMMAND")

    _add_rollout(sub)

    _add_evaluate(sub)

    _add_train(sub)

    _add_tune(sub)

    _add_audit(sub)
    _add_clone(sub)

    _add_reproduce(sub)

    _add_card(sub)

    _add_timespace(sub)

    _add_bench(sub)
    return p


def _add_rollout(sub) -> None:
    """The ``rollout`` verb."""
    r = _verb(sub, "rollout", "run one episode and print a summary",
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
    r.set_defaults(func=cmd_rollout)


def _add_evaluate(sub) -> None:
    """The ``evaluate`` verb."""
    e = _verb(sub, "evaluate", "sweep (x_a, d) settings x controllers x seeds",
              "Sweep controllers over a grid of (x_a, d) start settings and seeds (in SUMO; the "
              "oracle analytically), write one CSV row per episode and a manifest to "
              "OUT/SCENARIO/, and print a summary per controller.",
              ["marl-ems evaluate --scenario paper_1x2 --controllers idle,shockwave,oracle --seeds 5",
               "marl-ems evaluate --scenario paper_1x2 --controllers rl:train/policies/paper_1x2,shockwave "
               "--grid held_out",
               "marl-ems evaluate --scenario paper_1x1 --controllers idle --grid '40,60;1,16' --seeds 1"])  # fmt: skip
    e.add_argument("--scenario", default="paper_1x2", help="name(s), comma-separated, or YAML path")
    e.add_argument(
        "--controllers",
        default="idle,shockwave,oracle",
        help="idle,shockwave,platoon_split,oracle,rl:PATH,py:MODULE:CLASS (or py:FILE.py:CLASS)",
    )
    e.add_argument("--grid", default="default",
                   help="start settings: default (the scenario's evaluation.grid) | held_out "
                   "(evaluation.held_out) | 'x_a,d;x_a,d;...'")  # fmt: skip
    e.add_argument("--seeds", type=int, default=5, help="episodes per setting and controller")
    e.add_argument("--workers", type=int, default=2, help="processes, one SUMO each")
    e.add_argument("--out", default="results",
                   help="results folder: rows in OUT/SCENARIO/episodes.csv")  # fmt: skip
    e.add_argument(
        "--record", default="none", help="trajectories: none | all | setting indices 0,13"
    )
    e.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scenario key")
    e.add_argument(
        "--penetration", default=None, help="CAV penetration rates, e.g. 0,0.1,0.25,0.5,1"
    )
    e.add_argument("--max-cavs", type=int, default=64, help="agent slots with --penetration")
    e.add_argument("--strict", action="store_true", help=STRICT_HELP)
    _add_backend(e)
    e.add_argument("--signal-controllers", default=None,
                   help="scenarios with signal agents: fixed,preempt,max_pressure,rl:PATH,py:MODULE:CLASS "
                   "(default fixed); every controller runs with each")  # fmt: skip
    e.set_defaults(func=cmd_evaluate)


def _add_train(sub) -> None:
    """The ``train`` verb."""
    t = _verb(sub, "train", "shared-policy PPO, one policy per agent kind (cav, tls)",
              "Train shared-policy PPO, one policy per agent kind (cav, tls), with checkpoints, "
              "periodic evaluation and policy bundles in the run folder (policy/, best/).",
              ["marl-ems train --scenario paper_1x2 --seed 0 --out runs/paper_1x2_s0",
               "marl-ems train --config train/configs/paper_1x1.yaml --total-steps 4096 --out runs/try",
               "marl-ems train --resume runs/paper_1x2_s0",
               "marl-ems train --resume runs/paper_1x2_s0 --total-steps 400000"])  # fmt: skip
    t.add_argument("--scenario", default=None,
                   help="a scenario name or YAML (default: the config's)")  # fmt: skip
    t.add_argument(
        "--config", default=None, help="training YAML (default train/configs/SCENARIO.yaml)"
    )
    t.add_argument("--total-steps", type=int, default=None,
                   help="agent steps of every learning kind (default: the config's total_steps); "
                   "with --resume: extend the run to this many")  # fmt: skip
    t.add_argument("--workers", type=int, default=None,
                   help="processes, one SUMO each (default: the config's workers)")  # fmt: skip
    t.add_argument("--seed", type=int, default=None,
                   help="training seed (default: the config's seed)")  # fmt: skip
    t.add_argument("--out", default=None,
                   help="run folder, e.g. runs/NAME (required unless --resume)")  # fmt: skip
    t.add_argument(
        "--resume", default=None, metavar="RUN", help="continue runs/NAME from its last checkpoint"
    )
    t.add_argument("--backend", choices=("sb3", "rllib"), default=None,
                   help="sb3: the project's rollout workers and SB3's PPO update (one per kind); rllib: RLlib "
                   "PPO (new API stack) with policy mapping by agent kind (the [ray] extra) "
                   "(default: sb3; with --resume: the run's)")  # fmt: skip
    t.add_argument("--address", default=None,
                   help="with --backend rllib: Ray cluster (auto | HOST:PORT); default: local")  # fmt: skip
    t.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a training key (ppo.n_steps=256)",
    )
    t.set_defaults(func=cmd_train)


def _add_tune(sub) -> None:
    """The ``tune`` verb."""
    tu = _verb(sub, "tune", "search reward weights and PPO settings on Ray Tune",
               "Search reward weights and PPO settings on Ray Tune (the [ray] extra): one training "
               "per trial; the trials and their scores in the search folder's trials.csv.",
               ["marl-ems tune --config train/tune/paper_1x2.yaml --out runs/tune/paper_1x2",
                "marl-ems tune --out runs/tune/paper_1x2 --resume",
                "marl-ems tune --out runs/tune/paper_1x2 --collect"])  # fmt: skip
    tu.add_argument("--config", default=None,
                    help="search YAML, e.g. train/tune/paper_1x2.yaml (not with --resume)")  # fmt: skip
    tu.add_argument("--out", default=None, help="search folder (default: runs/tune/NAME)")
    tu.add_argument(
        "--address", default=None, help="Ray cluster (auto | HOST:PORT); default: local"
    )
    tu.add_argument("--resume", action="store_true", help="continue the search in --out")
    tu.add_argument("--collect", action="store_true",
                    help="write trials.csv from the saved Tune experiment, running nothing")  # fmt: skip
    tu.add_argument("--rerank", action="store_true",
                    help="re-evaluate each trial's best/ on the scenario's held-out settings now")  # fmt: skip
    tu.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a search key (trial.total_steps=4000)")  # fmt: skip
    tu.set_defaults(func=cmd_tune)


def _add_reproduce(sub) -> None:
    """The ``reproduce`` verb."""
    rp = _verb(sub, "reproduce", "sweeps of both paper scenarios, figures and the report",
               "Run the sweeps of both paper scenarios (baselines, oracle, shipped policies; CAV "
               "penetration; the signal study), draw the figures and write the report "
               "(OUT/index.md and OUT/index.html).",
               ["marl-ems reproduce --quick",
                "marl-ems reproduce --out report --results results --workers 4"])  # fmt: skip
    rp.add_argument("--quick", action="store_true", help="one seed, a few settings (CI)")
    rp.add_argument("--out", default="report", help="report folder: index.md, index.html, figures")
    rp.add_argument("--results", default="results", help="folder the sweeps' rows are written to")
    rp.add_argument("--workers", type=int, default=2, help="processes, one SUMO each")
    _add_backend(rp)
    rp.set_defaults(func=cmd_reproduce)


def _add_card(sub) -> None:
    """The ``card`` verb."""
    cd = _verb(sub, "card", "evaluate a policy bundle and write its MODEL_CARD.md",
               "Evaluate a policy bundle beside the baselines on its scenario's settings, write "
               "MODEL_CARD.md into the bundle and print it.",
               ["marl-ems card --policy train/policies/paper_1x2 --seeds 5"])  # fmt: skip
    cd.add_argument("--policy", required=True, help="bundle folder, e.g. train/policies/paper_1x2")
    cd.add_argument("--seeds", type=int, default=5, help="episodes per setting and controller")
    cd.add_argument("--workers", type=int, default=2, help="processes, one SUMO each")
    cd.add_argument("--notes", default=None, help="a text file appended as the card's notes")
    cd.add_argument("--search", default=None, help="the marl-ems tune folder that chose the config")
    cd.add_argument("--seed-search", default=None,
                    help="a marl-ems tune folder over seeds of the config: each seed on the grid")  # fmt: skip
    cd.set_defaults(func=cmd_card)


def _add_timespace(sub) -> None:
    """The ``timespace`` verb."""
    ts = _verb(sub, "timespace", "time-space diagram of one setting, a panel per controller",
               "Record one episode (seed 0) of one (x_a, d) setting per controller and draw its "
               "time-space diagram, one panel per controller; prints the figure files.",
               ["marl-ems timespace --scenario paper_1x2 --x-a 16 --d 46 --controllers shockwave,idle"])  # fmt: skip
    ts.add_argument("--scenario", default="paper_1x2", help="name or YAML path")
    ts.add_argument("--x-a", type=finite_float, required=True,
                    help="CAV start, m upstream of stop line 1 (negative: downstream)")  # fmt: skip
    ts.add_argument("--d", type=finite_float, required=True,
                    help="EMS vehicle start, m upstream of stop line 1")  # fmt: skip
    ts.add_argument("--controllers", default="rl:train/policies/paper_1x2,shockwave,idle",
                    help="comma-separated, one panel each (as in evaluate --controllers)")  # fmt: skip
    ts.add_argument("--out", default="report/timespace",
                    help="folder of the figures; the recorded episodes go to OUT/results/X_A_D "
                    "(one folder per setting)")  # fmt: skip
    ts.set_defaults(func=cmd_timespace)


def _add_bench(sub) -> None:
    """The ``bench`` verb."""
    b = _verb(sub, "bench",
              "env steps/s vs raw libsumo and reset time (a scenario with "
              "signal agents: with vs without them); or --sweep, --train, --soak",
              "Time the env: steps/s against raw libsumo and the reset time (a scenario with "
              "signal agents: with and without them); or, instead, an evaluation sweep (--sweep), "
              "training (--train), a CAV penetration rate (--penetration) or a soak (--soak).",
              ["marl-ems bench --scenario paper_1x2",
               "marl-ems bench --sweep --seeds 2 --workers 2",
               "marl-ems bench --train --scenario paper_1x2 --steps 40000"])  # fmt: skip
    b.add_argument("--scenario", default="paper_1x2", help="name or YAML path")
    b.add_argument(
        "--episodes", type=int, default=10, help="rounds (raw, idle env, commanded env each)"
    )
    b.add_argument("--sweep", action="store_true", help="time the default evaluation sweep instead")
    b.add_argument(
        "--train", action="store_true", help="time training instead (vs raw libsumo, SB3+SuperSuit)"
    )
    b.add_argument("--steps", type=int, default=40_000, help="with --train: steps to time")
    b.add_argument(
        "--penetration", type=finite_float, default=None, help="time steps at this CAV rate vs 0"
    )
    b.add_argument("--soak", type=int, nargs="?", const=1000, default=None, metavar="N",
                   help="N episodes (default 1000) through one env and the evaluate pool: "
                   "memory at start/middle/end, SUMO processes before/after, episodes/s")  # fmt: skip
    b.add_argument("--seeds", type=int, default=5, help="with --sweep: episodes per setting")
    b.add_argument("--workers", type=int, default=2, help="with --sweep, --train or --soak")
    b.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="with --train: override a training key (ppo.overlap_update=true)")  # fmt: skip
    b.add_argument("--backend", choices=("local", "ray", "rllib"), default="local",
                   help="with --sweep: ray times the sweep on the local pool and then on Ray "
                   "(same --workers) and prints Ray's overhead per episode; with --train: "
                   "rllib times RLlib against the project's rollout workers (--samplers each)")  # fmt: skip
    b.add_argument("--address", default=None,
                   help="with --sweep --backend ray: Ray cluster (auto | HOST:PORT)")  # fmt: skip
    b.add_argument("--samplers", type=int, default=1,
                   help="with --train --backend rllib: env runners / rollout workers each")  # fmt: skip
    b.set_defaults(func=cmd_bench)


def is_user_error(e: BaseException) -> bool:
    """An error to report as one line: any exception class defined in marl_ems (ConfigError,
    BundleError, CheckpointError, WorkerError, SimulationError, ...), a ValueError (bad input)
    or an OSError (a file that cannot be read or written). Others are bugs: traceback."""
    return isinstance(e, ValueError | OSError) or any(
        c.__module__.split(".")[0] == "marl_ems" for c in type(e).__mro__
    )


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, MarlEmsWarning):
        print(f"marl-ems: warning: {message}", file=file or sys.stderr)
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


_default_showwarning = warnings.showwarning


EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE: what a shell reports for a Unix tool stopped so

_TERMINATED: list[int] = []  # the SIGTERM this process received, once it has


def _on_sigterm(signum: int, frame) -> None:
    """SIGTERM (what ``timeout``, Slurm and ``docker stop`` send) as Ctrl-C: a
    KeyboardInterrupt where the program is, so that every verb's Ctrl-C path runs (train's
    checkpoint and run.json ``interrupted``, evaluate's rows kept, tune's graceful stop),
    then one line and exit 143. A second SIGTERM while that cleans up is ignored (SIGKILL
    ends it at once)."""
    if _TERMINATED:
        return
    _TERMINATED.append(signum)
    raise KeyboardInterrupt


def _interrupted_status(e: BaseException) -> int:
    """128 + the signal that interrupted: 130 for Ctrl-C (SIGINT), 143 for SIGTERM."""
    import signal

    signum = getattr(e, "signum", None) or (_TERMINATED[0] if _TERMINATED else signal.SIGINT)
    return 128 + int(signum)


def _by(e: BaseException) -> str:
    """' by SIGTERM' where SIGTERM interrupted, '' for Ctrl-C."""
    import signal

    return " by SIGTERM" if _interrupted_status(e) == 128 + signal.SIGTERM else ""


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """The block with SIGTERM handled as Ctrl-C (_on_sigterm), in the main thread."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _TERMINATED.clear()
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _reader_gone() -> bool:
    """After a BrokenPipeError: whether the reader of stdout (or stderr) has gone away, as in
    ``marl-ems ... | head -3``, rather than a pipe of our own (a worker's). Those streams are
    then pointed at os.devnull, so that nothing else written to them fails, the interpreter's
    flush at exit included (Python's documented recipe for SIGPIPE)."""
    try:
        import select

        poll = select.poll()
        fds = {sys.stdout.fileno(), sys.stderr.fileno()}
        for fd in fds:
            poll.register(fd, select.POLLOUT)
        gone = {fd for fd, ev in poll.poll(0) if ev & (select.POLLERR | select.POLLHUP)}
    except (AttributeError, OSError, ValueError):  # no poll (Windows), or no real descriptors
        return True
    devnull = os.open(os.devnull, os.O_WRONLY)
    for fd in gone:
        os.dup2(devnull, fd)
    os.close(devnull)
    return bool(gone)


def _flush_stdout() -> None:
    """Flush stdout now, so that a reader that went away is seen here, not at exit."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        if not _reader_gone():
            raise
        raise SystemExit(EXIT_BROKEN_PIPE) from None


# Options whose value may start with '-' (a negative x_a): argparse takes "-191,8.5" for an
# option, so "--grid -191,8.5" is read as "--grid=-191,8.5".
NEGATIVE_VALUE_OPTIONS = ("--grid", "--x-a", "--d")


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """``--grid -191,8.5`` as ``--grid=-191,8.5`` (and the same for --x-a and --d)."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in NEGATIVE_VALUE_OPTIONS:
            nxt = next(it, None)
            if nxt is not None and nxt[:1] == "-" and nxt[1:2].isdigit():
                out.append(f"{a}={nxt}")
                continue
            out.append(a)
            if nxt is not None:
                out.append(nxt)
            continue
        out.append(a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = _join_negative_values(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit:  # --help, --version, a usage error: printed already
        _flush_stdout()
        raise
    debug = args.debug or os.environ.get("MARL_EMS_DEBUG", "") not in ("", "0")
    warnings.showwarning = _show_warning
    with _sigterm_as_interrupt():
        return _run(args, debug)


def _run(args: argparse.Namespace, debug: bool) -> int:
    try:
        rc = args.func(args)
        _flush_stdout()
        return rc
    except KeyboardInterrupt as e:  # evaluate's says how many rows were kept
        if debug:
            traceback.print_exc()
        print(f"marl-ems: interrupted{_by(e)}{f': {e}' if str(e) else ''}", file=sys.stderr)
        return _interrupted_status(e)
    except Exception as e:
        if isinstance(e, BrokenPipeError) and _reader_gone():
            return EXIT_BROKEN_PIPE  # stop quietly, as Unix tools do
        if not is_user_error(e):
            raise
        if debug:
            traceback.print_exc()
        msg = str(e) or type(e).__name__
        if not debug:  # a worker's traceback travels in its WorkerError's message
            head, sep, _ = msg.partition("\nTraceback (most recent call last):")
            msg = head.rstrip() + (" (the worker's traceback: --debug)" if sep else "")
        if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
            msg = f"{e.filename}: {msg}"
        print(f"marl-ems: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
