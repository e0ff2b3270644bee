"""marl-ems train: shared-policy PPO (sb3 or rllib), a new run or a resumed one."""

from __future__ import annotations

import argparse
import functools
import os
import sys

from marl_ems.cli.common import add_verb, overrides_from
from marl_ems.cli.sigterm import interrupted_by, interrupted_status


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``train`` verb's sub-parser and arguments."""
    t = add_verb(sub, "train", "shared-policy PPO, one policy per agent kind (cav, tls)",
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
    return t


def run(args: argparse.Namespace) -> int:
    from marl_ems.config import check_value
    from marl_ems.trainers.config import TrainConfig, default_train_config_path, load_train_config
    from marl_ems.trainers.run import RunComplete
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
    over = overrides_from(args.set)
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
        print(f"interrupted{interrupted_by(e)}: {where}; run.json says interrupted; resume with "
              f"marl-ems train --resume {args.out}", file=sys.stderr)  # fmt: skip
        return interrupted_status(e)
    _print_bundles(bundle)
    return 0


def _run_backend(folder: str, asked: str) -> str:
    """The backend a run folder was trained with (run.json's ``backend``; sb3 before it was
    recorded): --resume continues with it whatever --backend says."""
    import json
    from pathlib import Path

    try:
        meta = json.loads((Path(folder) / "run.json").read_text())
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


def _print_bundles(bundle) -> None:
    """The run's bundle and its other kinds' beside it (policy_tls/ next to policy/)."""
    from pathlib import Path

    bundle = Path(bundle)
    print(f"policy bundle: {bundle}")
    for other in sorted(bundle.parent.glob(f"{bundle.name}_*")):
        if (other / "SHA256SUMS").exists():
            print(f"policy bundle ({other.name[len(bundle.name) + 1 :]}): {other}")
