"""``evaluate --backend ray``: every (setting, controller, seed) episode a Ray task.

The driver (``marl_ems.evaluate``) reads the results folder, checks the bundles and writes the
CSV, the manifest and the trajectories; tasks only simulate and return their row (and, with
--record, the trajectory arrays), so a cluster's workers need no shared disk. Each Ray worker
process keeps one env (one libsumo) for the sweep's config and reuses it for every task it
runs, as a pool worker does. The only module that imports Ray for sweeps.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from typing import Any

from marl_ems.config import ScenarioConfig
from marl_ems.episodes import Task, cached_controller, episode_row, eval_env
from marl_ems.results import config_hash

INSTALL = "pip install -e '.[ray]'"

# This worker process's env, for one config at a time (a later sweep with another config,
# in the same Ray session, closes it first: one libsumo per process).
_CACHE: dict[str, Any] = {}


def check_ray(address: str | None) -> None:
    """Ray importable and ``address`` of a form Ray takes (before anything runs)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ValueError(f"--backend ray needs Ray: {INSTALL}") from None
    if address is None or address == "auto" or address.startswith("ray://"):
        return
    host, sep, port = address.rpartition(":")
    if not (sep and host and port.isdigit()):
        raise ValueError(f"--address '{address}': write auto or HOST:PORT (e.g. 10.0.0.1:6379)")


# Ray's own notices that say nothing about a run of this toolkit: RLlib's banner that PPO
# runs on its new API stack (the default), the deprecation of RLlib's internal RLModuleConfig
# (raised inside RLlib, not by the project's module), Tune's hint to install gputil.
RAY_NOTICES = {
    "ray.rllib.algorithms.algorithm_config": "on the new API stack!",
    "ray._common.deprecation": "RLModule(config=[RLModuleConfig",
    "ray.tune.utils.util": "Install gputil",
}


class _DropNotice(logging.Filter):
    def __init__(self, text: str):
        super().__init__()
        self.text = text

    def filter(self, record: logging.LogRecord) -> bool:
        return self.text not in record.getMessage()


def quiet_ray_notices() -> None:
    """Drop RAY_NOTICES' lines from this process's console (once per logger)."""
    for name, text in RAY_NOTICES.items():
        log = logging.getLogger(name)
        if not any(isinstance(f, _DropNotice) for f in log.filters):
            log.addFilter(_DropNotice(text))


def init_ray(**kwargs: Any):
    """``ray.init`` with SIGTERM blocked while Ray starts its processes (GCS, raylet, workers),
    which inherit the mask: a SIGTERM to the whole process group (``timeout``, ``kill -TERM
    -PGID``) then reaches this driver only, which stops gracefully, instead of killing Ray
    under it (Ray blocks SIGINT in them so for a terminal's Ctrl-C). ``ray.shutdown`` still
    ends them (SIGKILL after its SIGTERM)."""
    import signal
    import threading

    import ray

    quiet_ray_notices()
    if threading.current_thread() is not threading.main_thread():
        return ray.init(**kwargs)
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        return ray.init(**kwargs)
    finally:  # a SIGTERM that came meanwhile is delivered now, to this process's handler
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def ray_session(address: str | None, workers: int):
    """Use the Ray already initialized in this process, or start one for the block: a local
    Ray with ``workers`` CPUs, or a connection to the cluster at ``address``."""
    import ray

    if ray.is_initialized():
        yield
        return
    kw: dict[str, Any] = dict(include_dashboard=False, logging_level=logging.WARNING)
    if address is not None:
        _probe(address)
    try:
        if address is None:  # "local": a new Ray, never a cluster `ray start` left running here
            init_ray(address="local", num_cpus=workers, **kw)
        else:
            init_ray(address=address, **kw)
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"could not start or reach {where}: {first}") from None
    try:
        yield
    finally:
        ray.shutdown()


def _probe(address: str) -> None:
    """Refuse an address where no Ray head answers (ray.init would retry it for ever)."""
    import socket

    if address.startswith("ray://"):
        return  # Ray Client: ray.init fails on its own
    target = address
    if address == "auto":  # the cluster ``ray start`` on this machine last wrote down
        try:
            from ray._private.services import canonicalize_bootstrap_address

            target = canonicalize_bootstrap_address("auto") or ""
        except Exception:  # noqa: BLE001 - an internal helper: let ray.init say what is wrong
            return
        if not target:
            return  # ray.init says that no running Ray instance was found
    host, _, port = target.rpartition(":")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except (OSError, ValueError) as e:
        shown = address if target == address else f"{address} ({target})"
        raise ValueError(f"no Ray head answers at {shown}: {e}; start one with "
                         "'ray start --head' or check the address") from None  # fmt: skip


def _episode(chash: str, shared: list, task: Task) -> tuple[dict[str, Any], dict | None, str]:
    """The Ray task: one episode in this worker's env; (row, trajectories, node id).

    ``shared`` holds the refs of the config and the bundles, nested so that Ray does not
    fetch them for every task: a worker gets them once per sweep, when its cache misses."""
    import ray

    cfg_ref, pol_ref = shared
    if _CACHE.get("key") != chash:
        if "env" in _CACHE:
            _CACHE.pop("env").close()
        _CACHE.clear()
        # (a terminal's Ctrl-C does not reach this process: Ray starts each worker in a
        # process group of its own; the driver stops submitting and shuts its Ray down)
        cfg = ray.get(cfg_ref)
        _CACHE.update(key=chash, cfg=cfg, env=eval_env(cfg))
    if _CACHE.get("policies_ref") != pol_ref.hex():  # a new sweep: its own bundles
        _CACHE.update(policies_ref=pol_ref.hex(), policies=ray.get(pol_ref), controllers={})
    ctrl = cached_controller(_CACHE["controllers"], task.controller, _CACHE["policies"],
                             task.signal_controller)  # fmt: skip
    row, traj = episode_row(_CACHE["cfg"], _CACHE["env"], ctrl, task)
    return row, traj, ray.get_runtime_context().get_node_id()


def _cluster(ray, address: str | None) -> dict[str, Any]:
    res = ray.cluster_resources()
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    # no machine addresses (node IPs, the --address given) in a results folder that ships
    return {
        "address": "local" if address is None else "cluster",
        "cluster_resources": {k: res[k] for k in sorted(res) if not k.startswith("node:")},
        "nodes": {
            n["NodeID"]: {
                "head": "node:__internal_head__" in n.get("Resources", {}),
                "cpus": n.get("Resources", {}).get("CPU", 0),
                "tasks": 0,
            }
            for n in nodes
        },
    }


def run_ray(
    cfg: ScenarioConfig,
    tasks: list[Task],
    workers: int,
    policies: dict[str, tuple[dict, dict]],
    address: str | None,
    info: dict[str, Any],
) -> Iterator[tuple[dict[str, Any], dict | None]]:
    """(row, trajectories or None) of every task as Ray tasks finish (one CPU each); ``info``
    gets the cluster (address, resources, nodes with the tasks each ran). Closing the
    generator (Ctrl-C, an error) submits no more tasks; those in flight finish unread."""
    import ray
    from ray.exceptions import RayTaskError

    with ray_session(address, workers):
        info.update(_cluster(ray, address))
        cpus = max(int(info["cluster_resources"].get("CPU", 1)), 1)
        remote = ray.remote(num_cpus=1)(_episode)
        shared = [ray.put(cfg), ray.put(policies)]  # shipped once, not per task
        chash = config_hash(cfg)
        todo = iter(tasks)
        # A window of tasks in flight (every CPU busy and one more queued each) rather than
        # thousands submitted at once: cheap waits, and a Ctrl-C leaves little running.
        pending: dict[Any, Task] = {}

        def submit(n: int) -> None:
            for t in todo:
                pending[remote.remote(chash, shared, t)] = t
                if len(pending) >= n:
                    return

        submit(2 * cpus)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    pending.pop(ref)
                    try:
                        row, traj, node = ray.get(ref)
                    except RayTaskError as e:  # the worker's own error, as the pool gives it
                        cause = getattr(e, "cause", None)
                        raise (cause if isinstance(cause, Exception) else e) from None
                    nodes = info["nodes"]
                    new = {"head": False, "cpus": 0, "tasks": 0}  # joined since
                    nodes.setdefault(node, new)["tasks"] += 1
                    submit(2 * cpus)
                    yield row, traj
        finally:
            # Ctrl-C or an error: nothing more is submitted. The tasks in flight are not
            # ray.cancel()ed: in Ray 2.61 a cancel that races with a task finishing aborts the
            # driver on a RAY_CHECK (task_manager.cc "Tried to complete task that was not
            # pending", ray-project/ray#54846), seen here once in five Ctrl-Cs. At most two
            # per CPU are in flight, each one episode: they end within a second, their rows
            # dropped, and a local Ray's shutdown (ray_session) stops its workers anyway.
            pending.clear()
