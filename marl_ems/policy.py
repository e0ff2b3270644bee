"""Learned policies as files users can trust, and as a controller.

A bundle is a folder with ``policy.pt`` (the actor-critic's state dict: tensors only, loaded
with ``torch.load(weights_only=True)``), ``policy.json`` (architecture, observation layout and
scaling, scenario name and hashes, training facts) and ``SHA256SUMS`` (a SHA-256 for each of
the two). Nothing pickled is ever loaded. The network is stable-baselines3's ``MlpPolicy``
layout (separate tanh MLPs for policy and value, a linear head each, a state-independent
log-std), so a trained SB3 policy exports as is and the forward pass can be rebuilt from the
state dict alone, in numpy (rollout workers) or torch (evaluation).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from marl_ems.config import ScenarioConfig
from marl_ems.controllers.base import Actions, Controller, EpisodeContext
from marl_ems.observations import (
    ELAPSED_FEATURES,
    OBS_FEATURES,
    OBS_HIGH,
    OBS_LOW,
    POSITION_SCALE_M,
    elapsed_feature,
    observation_bounds,
    observation_features,
)
from marl_ems.results import file_sha256, read_sums, sums_text, umask_mode

BUNDLE_FORMAT = 1
PI = "mlp_extractor.policy_net"
VF = "mlp_extractor.value_net"


class BundleError(ValueError):
    """A policy bundle that is missing, altered or not a bundle."""


def observation_scaling(cfg: ScenarioConfig, kind: str = "cav") -> dict[str, float]:
    """The scenario values a kind's observation is scaled by (what the env divides by):
    recorded in a bundle, so that a scenario scaling the same features otherwise (another
    ``vehicles.ems_speed``, ``agents.sensor_range``, ...) is refused, not fed numbers that
    mean something else."""
    if kind not in ("cav", "tls"):
        return {}  # a kind of one's own: its observation is its own (features and bounds)
    if kind == "tls":
        return {"signals.max_green": float(cfg.signals.max_green),
                "signals.v2i_range": float(cfg.signals.v2i_range),
                "network.lanes": float(cfg.network.lanes)}  # fmt: skip
    return {"vehicles.ems_speed": float(cfg.vehicles.ems_speed),
            "agents.sensor_range": float(cfg.agents.sensor_range),
            "agents.v2v_range": float(cfg.agents.v2v_range),
            "network.lanes": float(cfg.network.lanes),
            "position_scale_m": float(POSITION_SCALE_M)}  # fmt: skip


_SCALING = {  # policy.json's words for how each built-in kind scales its observation
    "tls": "t_phase / signals.max_green, queues / lane capacity, occupancy / 100 %, "
    "ems_dist / signals.v2i_range, ems_lane / (network.lanes - 1)",
    "cav": f"speeds / vehicles.ems_speed, gaps / agents.sensor_range, x / {POSITION_SCALE_M} m",
}


def _layers(params: dict[str, np.ndarray], prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    idx = sorted(
        {int(k[len(prefix) + 1 :].split(".")[0]) for k in params if k.startswith(prefix + ".")}
    )
    return [(params[f"{prefix}.{i}.weight"], params[f"{prefix}.{i}.bias"]) for i in idx]


class NumpyActorCritic:
    """The SB3 MlpPolicy forward pass (tanh hidden layers, diagonal Gaussian) in float32 numpy:
    the action mean per step in rollout workers and evaluation, values and log-probabilities
    batched over a rollout."""

    def __init__(self, params: dict[str, np.ndarray]):
        p = {k: np.asarray(v, dtype=np.float32) for k, v in params.items()}
        self.pi = _layers(p, PI)
        self.vf = _layers(p, VF)
        self.action_w, self.action_b = p["action_net.weight"], p["action_net.bias"]
        self.value_w, self.value_b = p["value_net.weight"], p["value_net.bias"]
        # a Gaussian policy's (CAVs); a categorical one (signals' Discrete actions) has none
        self.log_std = p.get("log_std")

    @staticmethod
    def _mlp(x: np.ndarray, layers) -> np.ndarray:
        for w, b in layers:
            x = np.tanh(x @ w.T + b)
        return x

    def mean(self, obs: np.ndarray) -> np.ndarray:
        return self._mlp(obs, self.pi) @ self.action_w.T + self.action_b

    def value(self, obs: np.ndarray) -> np.ndarray:
        return (self._mlp(obs, self.vf) @ self.value_w.T + self.value_b)[:, 0]

    def log_prob(self, noise: np.ndarray) -> np.ndarray:
        """Log-probability of the actions mean + exp(log_std) * noise, summed over the last
        (action) axis, as SB3's DiagGaussianDistribution gives it."""
        return (-0.5 * noise**2 - self.log_std - 0.5 * np.log(2 * np.pi)).sum(axis=-1)


# --- bundles -------------------------------------------------------------------------------


def export_bundle(
    state_dict: dict[str, Any],
    folder: str | os.PathLike,
    meta: dict[str, Any],
    cfg: ScenarioConfig | None = None,
    observation: tuple[list[str], np.ndarray, np.ndarray] | None = None,
    action: str | None = None,
) -> Path:
    """Write a bundle atomically (a temp folder renamed into place). ``cfg``: the scenario
    whose observation the policy takes (its features and bounds); None: the paper's ten.
    ``observation`` (features, low, high) and ``action`` (its text in policy.json) override
    them for another agent kind (a signal's)."""
    import torch

    features, (low, high) = (
        (OBS_FEATURES, (OBS_LOW, OBS_HIGH))
        if cfg is None
        else (observation_features(cfg), observation_bounds(cfg))
    )
    if observation is not None:
        features, low, high = observation[0], np.asarray(observation[1]), np.asarray(observation[2])
    kind = str(meta.get("kind", "cav"))
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    os.chmod(tmp, umask_mode(directory=True))  # mkdtemp's 0700 would hide it from colleagues
    tensors = {k: v.detach().cpu().clone() for k, v in state_dict.items()}
    torch.save(tensors, tmp / "policy.pt")
    info = {
        "format": BUNDLE_FORMAT,
        "architecture": {
            "type": "sb3-mlp-actor-critic",
            "activation": "tanh",
            "pi": [
                int(w.shape[0]) for w, _ in _layers({k: v.numpy() for k, v in tensors.items()}, PI)
            ],
            "vf": [
                int(w.shape[0]) for w, _ in _layers({k: v.numpy() for k, v in tensors.items()}, VF)
            ],
            "action": action
            or "mean of a diagonal Gaussian, clipped to [-1, 1] x agents.max_accel",
        },
        "observation": {
            "features": list(features),
            "low": low.tolist(),
            "high": high.tolist(),
            "scaling": _SCALING.get(kind, f"agent kind {kind}'s own (marl_ems.agents)"),
            "normalization": "none beyond the env's fixed scaling",
        },
        **meta,
    }
    if cfg is not None:  # the values behind "scaling" (check_bundle_fits compares them)
        info["observation"]["scale"] = observation_scaling(cfg, kind)
    (tmp / "policy.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    (tmp / "SHA256SUMS").write_text(sums_text(tmp, ("policy.pt", "policy.json")))
    if folder.exists():
        old = folder.with_name(f".{folder.name}.old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(folder, old)
        os.replace(tmp, folder)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, folder)
    return folder


def _read_sums(path: Path) -> dict[str, str]:
    """SHA256SUMS as {file name: hex digest}; a malformed line is a corrupt bundle."""
    try:
        return read_sums(path)
    except ValueError as e:
        raise BundleError(f"{e} (altered or corrupt)") from None


def load_bundle(folder: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(parameters as numpy arrays, metadata), after checking every file's SHA-256, that
    policy.json is a bundle's and that every parameter is finite. Any fault is a BundleError
    naming the file."""
    import torch

    from marl_ems.resources import resolve_policy

    folder = resolve_policy(folder)
    sums_path = folder / "SHA256SUMS"
    if not sums_path.exists():
        raise BundleError(f"{folder} is not a policy bundle (no SHA256SUMS)")
    expected = _read_sums(sums_path)
    for name in ("policy.pt", "policy.json"):
        path = folder / name
        if name not in expected or not path.exists():
            raise BundleError(f"{folder}: {name} is missing")
        if file_sha256(path) != expected[name]:
            raise BundleError(
                f"{path} does not match its SHA-256 in SHA256SUMS (altered or corrupt)"
            )
    json_path = folder / "policy.json"
    try:
        meta = json.loads(json_path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise BundleError(f"{json_path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != BUNDLE_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise BundleError(f"{json_path}: bundle format {got} is not {BUNDLE_FORMAT}")
    pt_path = folder / "policy.pt"
    try:
        tensors = torch.load(pt_path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling problem is a bad bundle
        raise BundleError(f"{pt_path} could not be read safely: {e}") from None
    if not isinstance(tensors, dict) or not all(
        isinstance(v, torch.Tensor) for v in tensors.values()
    ):
        raise BundleError(f"{pt_path} does not hold a state dict of tensors")
    params = {k: v.numpy() for k, v in tensors.items()}
    bad = [k for k, v in params.items() if not np.isfinite(v).all()]
    if bad:
        raise BundleError(f"{pt_path}: parameters {bad} hold NaN or infinite values")
    return params, meta


def check_bundle_fits(
    meta: dict[str, Any], cfg: ScenarioConfig, folder: str | os.PathLike, strict: bool = False
) -> None:
    """A bundle's observation must be the env's, feature for feature (its weights' shape alone
    does not say so), with the same bounds and, where the bundle records them, the same
    scaling values (observation_scaling): BundleError otherwise. A bundle trained on another
    scenario is warned about with both names, or refused with ``strict``."""
    from marl_ems.errors import warn

    kind = str(meta.get("kind") or "cav")
    if kind == "cav" and brings_clock(meta, cfg):  # it adds t_elapsed itself (LearnedController)
        cfg = dataclasses.replace(cfg, agents=dataclasses.replace(cfg.agents, elapsed=True))
    features = observation_features(cfg)
    low, high = observation_bounds(cfg)
    if kind != "cav":  # a signal (or another kind's) policy takes its own agents' observation
        features, low, high = _kind_observation(cfg, kind, folder)
    where = Path(folder) / "policy.json"
    if kind == "cav" and cfg.agents.action == "hold_go" and not is_hold_go(meta):
        raise BundleError(f"{where}: a continuous-acceleration policy; scenario '{cfg.name}' "
                          "gives its CAVs the hold/go action (agents.action hold_go)")  # fmt: skip
    obs = meta.get("observation", {})
    obs = obs if isinstance(obs, dict) else {}
    theirs = obs.get("features")
    if theirs != list(features):
        raise BundleError(
            f"{where}: the policy takes the observation features "
            f"{theirs}, scenario '{cfg.name}' gives {list(features)}"
        )
    for side, ours in (("low", low), ("high", high)):
        try:
            got = np.asarray(obs.get(side), dtype=np.float64)
        except (TypeError, ValueError):
            got = np.array(np.nan)
        if got.shape != np.shape(ours):
            raise BundleError(f"{where}: the policy's observation bounds ({side}) are "
                              f"{obs.get(side)!r:.60}, not {len(ours)} numbers")  # fmt: skip
        odd = [f"{f} {a:g} (scenario: {b:g})" for f, a, b in zip(features, got, ours, strict=True)
               if not np.isclose(a, b, rtol=0, atol=1e-6)]  # fmt: skip
        if odd:
            raise BundleError(
                f"{where}: the policy's observation bounds ({side}) are not scenario "
                f"'{cfg.name}''s: {', '.join(odd[:4])}{' ...' if len(odd) > 4 else ''}"
            )
    scale = obs.get("scale")
    if isinstance(scale, dict):  # bundles written before it was recorded: names and bounds
        ours_scale = observation_scaling(cfg, kind)
        off = [f"{k} {scale[k]:g} (scenario: {v:g})" for k, v in ours_scale.items()
               if k in scale and not np.isclose(float(scale[k]), v, rtol=1e-9, atol=0)]  # fmt: skip
        if off:
            raise BundleError(
                f"{where}: the policy's observation was scaled by {', '.join(off)}: scenario "
                f"'{cfg.name}' scales its features otherwise (evaluate it with the values it "
                "was trained with)"
            )
    trained_on = meta.get("scenario", {}).get("name")
    if trained_on != cfg.name:
        msg = f"policy {folder} was trained on scenario '{trained_on}', not '{cfg.name}'"
        if strict:
            raise BundleError(f"{msg} (refused with --strict)")
        warn(f"{msg}; its results there may mean little")


def _kind_observation(cfg: ScenarioConfig, kind: str, folder: Any) -> tuple[tuple, Any, Any]:
    """(features, low, high) of a non-CAV kind's agents in the scenario's env (spaces only);
    BundleError if the scenario has none of them."""
    from marl_ems.agents import KINDS, load_scenario_kinds
    from marl_ems.env.corridor import EmsCorridorEnv

    load_scenario_kinds(cfg)
    if kind == "tls" and not cfg.signals.agents:
        raise BundleError(f"{folder} is a signal policy; scenario '{cfg.name}' has no "
                          "signal agents (signals.agents: false)")  # fmt: skip
    env = EmsCorridorEnv(cfg)
    prefix = KINDS[kind].prefix if kind in KINDS else None
    agents = [a for a in env.possible_agents if prefix is not None and a.startswith(prefix)]
    if not agents:
        raise BundleError(f"{folder} is a policy of agent kind '{kind}'; scenario '{cfg.name}' "
                          "has no agents of that kind")  # fmt: skip
    space = env.observation_space(agents[0])
    return tuple(env.kind_observation_features[kind]), space.low, space.high


def is_hold_go(meta: dict[str, Any]) -> bool:
    """A CAV policy trained with agents.action hold_go (a categorical over go, hold)."""
    action = str((meta.get("architecture") or {}).get("action", ""))
    return (meta.get("kind") or "cav") == "cav" and "hold_go" in action


def continuous_action(cfg: ScenarioConfig) -> ScenarioConfig:
    """The scenario with the CAVs' continuous action (agents.action accel): where the scripted
    controllers (which give accelerations) and so the references and baselines run. A hold/go
    bundle acts there as in its own env (LearnedController: hold is -1, go is SUMO's IDM)."""
    if cfg.agents.action == "accel":
        return cfg
    return dataclasses.replace(cfg, agents=dataclasses.replace(cfg.agents, action="accel"))


def brings_clock(meta: dict[str, Any], cfg: ScenarioConfig) -> bool:
    """Whether a CAV bundle takes t_elapsed (agents.elapsed) that the scenario's env does not
    give: its controller then counts the time since t0 itself, exactly as the env would."""
    feats = (meta.get("observation") or {}).get("features") or []
    return ELAPSED_FEATURES[0] in feats and not cfg.agents.elapsed


_HOLD = np.array([-1.0], dtype=np.float32)  # a hold/go policy's hold as an acceleration


class LearnedController(Controller):
    """A bundle behind the Controller interface: the deterministic action (the Gaussian's
    mean) for every CAV slot, one batched forward pass per step."""

    def __init__(
        self,
        folder: str | os.PathLike,
        loaded: tuple[dict[str, np.ndarray], dict[str, Any]] | None = None,
    ):
        """``loaded``: the bundle as ``load_bundle(folder)`` returned it, when it was already
        read (e.g. by a parent process, so a worker needs no torch)."""
        params, self.meta = loaded if loaded is not None else load_bundle(folder)
        self.net = NumpyActorCritic(params)
        self.name = f"rl:{Path(folder).name}"
        self._in_dim = int(self.net.pi[0][0].shape[1])
        # t_elapsed, for an env without agents.elapsed: its index, the step and the time
        feats = (self.meta.get("observation") or {}).get("features") or []
        self._clock_at = feats.index(ELAPSED_FEATURES[0]) if ELAPSED_FEATURES[0] in feats else -1
        self._dt, self._t = 0.5, 0.0
        self._hold_as_accel = True
        self._hold_go = is_hold_go(self.meta)

    def reset(self, context: EpisodeContext) -> None:
        self._dt, self._t = context.cfg.sim.step_length, 0.0
        # a hold/go CAV policy in an env with the continuous action: hold is the action -1,
        # go is None (IDM), exactly what agents.action hold_go makes of 1 and 0
        self._hold_as_accel = context.cfg.agents.action != "hold_go"

    def _with_clock(self, x: np.ndarray, t: float) -> np.ndarray:
        """Insert t_elapsed where the bundle has it (the env's value: s since t0 / scale)."""
        col = np.full((x.shape[0], 1), elapsed_feature(t), dtype=x.dtype)
        return np.concatenate((x[:, : self._clock_at], col, x[:, self._clock_at :]), axis=1)

    def act(self, observations: dict[str, np.ndarray]) -> Actions:
        agents = list(observations)
        if not agents:
            return {}
        x = np.array([observations[a] for a in agents])  # (np.stack costs 4x as much)
        t, self._t = self._t, self._t + self._dt
        if self._clock_at >= 0 and x.shape[1] == self._in_dim - 1:
            x = self._with_clock(x, t)
        if x.shape[1] != self._in_dim:
            feats = self.meta.get("observation", {}).get("features", [])
            raise ValueError(
                f"{self.name} takes {self._in_dim} observation features ({', '.join(feats)}), "
                f"the env gives {x.shape[1]}: evaluate it on the scenario settings it was trained "
                "with (agents.slot_indicator, agents.num_cavs)"
            )
        mean = self.net.mean(x)
        if self.net.log_std is None:  # a categorical policy: its likeliest action
            best = mean.argmax(axis=1)
            if self._hold_go and self._hold_as_accel:  # a hold/go CAV's, as accelerations
                return {a: (_HOLD if best[i] == 1 else None) for i, a in enumerate(agents)}
            return {a: int(best[i]) for i, a in enumerate(agents)}
        mean = np.clip(mean, -1.0, 1.0).astype(np.float32)
        return {a: mean[i] for i, a in enumerate(agents)}
