"""Signal agents (issue 15): the safety rules read back from SUMO itself under random actions,
preemption in hand-checked settings, the PettingZoo API with both kinds, determinism in
separate processes; the pure pieces (safety state machine, observation, reward, pressure,
SPaT) with hand-computed values."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import sumolib

from marl_ems.agents import signal as sigk
from marl_ems.agents.signal import (
    ADVANCE,
    ADVANCED,
    FORCED,
    KEEP,
    NONE,
    REFUSED,
    TRANSITION,
    SignalLayout,
    SignalTimer,
)
from marl_ems.config import ConfigError, config_from_dict, load_scenario
from marl_ems.controllers.base import EpisodeContext, IdleController
from marl_ems.controllers.signals import (
    FixedSignalController,
    JointController,
    MaxPressureController,
    make_signal_controller,
)
from marl_ems.ems_corridor_v0 import ActionError
from marl_ems.observations import SPAT_SCALE_S, spat_features
from tests.conftest import ROOT, run_python

G, Y, R = sigk.GREEN, sigk.YELLOW, sigk.ALL_RED


# --- the safety state machine, by hand -------------------------------------------------------


def plan_timer(phase: int = 0, elapsed: int = 1, min_steps: int = 4, max_steps: int = 10,
               decision: int = 2, all_red: int = 0) -> SignalTimer:  # fmt: skip
    if all_red:
        return SignalTimer((G, Y, R, G, Y, R), (62, 12, all_red, 62, 12, all_red), min_steps,
                           max_steps, decision, phase, elapsed)  # fmt: skip
    return SignalTimer((G, Y, G, Y), (62, 12, 62, 12), min_steps, max_steps, decision, phase,
                       elapsed)  # fmt: skip


def test_timer_refuses_advances_in_min_green_reads_only_decision_steps_and_runs_the_yellow():
    t = plan_timer(elapsed=1)
    assert not t.decides and t.before_step(True) == NONE  # elapsed 1: no decision, not read
    t.after_step()
    assert t.decides and t.before_step(True) == REFUSED  # elapsed 2 < min 4
    t.after_step()
    assert t.before_step(True) == NONE  # elapsed 3: not read
    t.after_step()
    assert t.before_step(True) == ADVANCED and (t.phase, t.elapsed) == (1, 0)
    for _ in range(12):  # the whole yellow, whatever is asked
        assert not t.decides and t.before_step(True) == NONE
        t.after_step()
    assert t.before_step(False) == TRANSITION and (t.phase, t.elapsed) == (2, 0)


def test_timer_forces_the_end_of_a_green_at_max_green_and_keeps_otherwise():
    t = plan_timer(phase=2, elapsed=0)
    for _ in range(10):
        assert t.before_step(False) == NONE
        t.after_step()
    assert t.elapsed == 10 and t.before_step(False) == FORCED and t.phase == 3


def test_timer_all_red_follows_the_yellow_for_its_duration():
    t = plan_timer(phase=0, elapsed=4, all_red=3)
    assert t.before_step(True) == ADVANCED and t.phase == 1
    for _ in range(12):
        t.after_step()
        t.before_step(True)
    assert t.phase == 2 and t.elapsed == 0  # the all-red
    for _ in range(3):
        t.after_step()
        assert t.phase == 2
        t.before_step(True)
    assert t.phase == 3  # then the other street's green


def test_earliest_change_for_spat_by_hand():
    chars = ("r", "r", "G", "y")  # the corridor's state in phases 0..3 (cross G, cross y, ...)
    # other street's green, 3 steps in, min 14: (14 - 3) + the cross yellow's 12
    assert plan_timer(phase=0, elapsed=3, min_steps=14).earliest_change_steps(chars) == 23
    assert plan_timer(phase=2, elapsed=20, min_steps=14).earliest_change_steps(chars) == 0
    assert plan_timer(phase=2, elapsed=5, min_steps=14).earliest_change_steps(chars) == 9
    assert plan_timer(phase=3, elapsed=5).earliest_change_steps(chars) == 7  # rest of yellow


# --- observation, reward, pressure, SPaT by hand ---------------------------------------------


def layout(k: int = 0, downstream=(None, None, None, None), stop_x: float = 0.0) -> SignalLayout:
    return SignalLayout(index=k, kinds=(G, Y, G, Y), durations=(31.0, 6.0, 31.0, 6.0),
                        serves=((2, 3), (), (0, 1), ()), corridor_green=2, downstream=downstream,
                        lanes=2, capacity=24, stop_line_x=stop_x, vehicles_at_full=35.0,
                        corridor_chars=("r", "r", "G", "y"))  # fmt: skip


def test_signal_observation_by_hand():
    o = sigk.signal_observation(
        phase=2, elapsed_s=15.0, halting=(12, 6, 0, 0, 3, 0, 24, 0),
        occupancy=(40.0, 20.0, 0, 0, 10.0, 0, 100.0, 0), ems_dist=75.0, ems_lane=1,
        n_phases=4, max_green=60.0, capacity=24, v2i_range=300.0, lanes=2,
    )  # fmt: skip
    want = [0, 0, 1, 0, 0.25, 0.5, 0.25, 0, 0, 0.125, 0, 1, 0,
            0.4, 0.2, 0, 0, 0.1, 0, 1, 0, 0.25, 1, 1]  # fmt: skip
    np.testing.assert_allclose(o, want, rtol=1e-6)
    out = sigk.signal_observation(2, 90.0, (0,) * 8, (0,) * 8, None, 0, 4, 60.0, 24, 300.0, 2)
    assert out[4] == 1.0 and not out[-3:].any()  # time clipped; EMS out of range: 0, 0, 0
    assert sigk.signal_observation_features(4, 2)[5] == "queue_corridor_0"


def test_ems_approach_only_upstream_within_range():
    assert sigk.ems_approach(250.0, 0.0, 300.0) == 250.0
    assert sigk.ems_approach(-10.0, 0.0, 300.0) is None  # past the stop line
    assert sigk.ems_approach(310.0, 0.0, 300.0) is None
    assert sigk.ems_approach(-100.0, -195.8, 300.0) == pytest.approx(95.8)
    assert sigk.ems_approach(None, 0.0, 300.0) is None


def test_reward_and_pressure_by_hand():
    assert sigk.signal_reward(10.0, 8.0, 4.0, 1.0, 0.1, 0.5) == pytest.approx(10 - 0.8 - 2)
    assert sigk.signal_reward(None, 8.0, 4.0, 1.0, 0.1, 0.5) == pytest.approx(-2.8)
    # signal 0's corridor approach (0) feeds signal 1's corridor approach (0)
    lay0 = layout(0, downstream=((1, 0), None, None, None))
    lay1 = layout(1, downstream=(None, (0, 1), None, None))
    veh = [(5, 3, 0, 0, 2, 2, 1, 1), (4, 1, 0, 0, 0, 0, 6, 0)]
    assert sigk.pressure(veh, 0, lay0, (0, 1)) == (5 - 4) + (3 - 1)
    assert sigk.pressure(veh, 0, lay0, (2, 3)) == 6
    assert sigk.pressure(veh, 1, lay1, (0, 1)) == 5 + 0  # leaves the network: as empty
    assert sigk.pressure(veh, 0, lay0) == 3 + 6
    assert sigk.cross_halting((1, 2, 3, 4, 5, 6, 7, 8), 2) == 5 + 6 + 7 + 8


def test_spat_features_by_hand():
    stops, sig, switch = (0.0, -195.8), ("G", "r"), (31.0, 40.0)
    assert spat_features(40.0, stops, sig, switch, 1.0) == (1.0, 30.0 / SPAT_SCALE_S)
    assert spat_features(-50.0, stops, sig, switch, 10.0) == (0.0, 30.0 / SPAT_SCALE_S)
    assert spat_features(-200.0, stops, sig, switch, 10.0) == (0.0, 0.0)  # past the last
    assert spat_features(5.0, stops, ("y", "r"), (200.0, 0.0), 0.0) == (0.5, 1.0)  # clipped


# --- controllers on hand-built observations --------------------------------------------------


def context(signals: tuple[SignalLayout, ...], scenario: str = "paper_1x1_signals"):
    cfg = load_scenario(scenario)
    names = tuple(sigk.tls_id(k) for k in range(len(signals)))
    return EpisodeContext(cfg, ("cav_0",), (1.0,), 16.0, 0.0, (1,), names, signals)


def obs_of(phase: int, elapsed_s: float, vehicles: tuple[int, ...], ems_dist=None) -> np.ndarray:
    occ = tuple(n * 100.0 / 35.0 for n in vehicles)  # 5 m vehicles on a 175 m lane
    return sigk.signal_observation(phase, elapsed_s, vehicles, occ, ems_dist, 0, 4, 60.0, 24,
                                   300.0, 2)  # fmt: skip


def test_max_pressure_advances_toward_the_heavier_approach():
    mp = MaxPressureController()
    mp.reset(context((layout(),)))
    # corridor green, past min green: 2 + 2 on the corridor, 5 per cross lane -> 20 > 4
    heavy_cross = obs_of(2, 10.0, (2, 2, 0, 0, 5, 5, 5, 5))
    assert mp.act({"tls_0": heavy_cross}) == {"tls_0": ADVANCE}
    assert mp.act({"tls_0": obs_of(2, 10.0, (9, 9, 0, 0, 2, 2, 2, 2))}) == {"tls_0": KEEP}
    assert mp.act({"tls_0": obs_of(2, 3.0, (2, 2, 0, 0, 5, 5, 5, 5))}) == {"tls_0": KEEP}  # min
    assert mp.act({"tls_0": obs_of(0, 10.0, (9, 9, 0, 0, 2, 2, 2, 2))}) == {"tls_0": ADVANCE}
    assert mp.act({"tls_0": obs_of(1, 3.0, (9, 9, 0, 0, 2, 2, 2, 2))}) == {"tls_0": KEEP}  # yellow
    # a full downstream lane takes the corridor's pressure away (1x2: 0 feeds 1)
    lays = (layout(0, ((1, 0), None, None, None)), layout(1, (None, (0, 1), None, None), -195.8))
    mp.reset(context(lays, "paper_1x2_signals"))
    here = obs_of(2, 10.0, (6, 6, 0, 0, 3, 3, 0, 0))
    assert mp.act({"tls_0": here, "tls_1": obs_of(2, 10.0, (0,) * 8)})["tls_0"] == KEEP
    assert (
        mp.act({"tls_0": here, "tls_1": obs_of(2, 10.0, (6, 6, 0, 0, 0, 0, 0, 0))})["tls_0"]
        == ADVANCE
    )  # 12 - 12 = 0 < 6


def test_fixed_and_preempt_decisions_by_hand():
    fx = make_signal_controller("fixed")
    fx.reset(context((layout(),)))
    assert fx.act({"tls_0": obs_of(2, 30.5, (0,) * 8)}) == {"tls_0": KEEP}
    assert fx.act({"tls_0": obs_of(2, 31.0, (0,) * 8)}) == {"tls_0": ADVANCE}
    pre = make_signal_controller("preempt")
    pre.reset(context((layout(),)))
    # EMS in range: hold the corridor's green past the plan; cut the cross green at min green
    assert pre.act({"tls_0": obs_of(2, 40.0, (0,) * 8, ems_dist=80.0)}) == {"tls_0": KEEP}
    assert pre.act({"tls_0": obs_of(0, 6.0, (0,) * 8, ems_dist=80.0)}) == {"tls_0": KEEP}
    assert pre.act({"tls_0": obs_of(0, 7.0, (0,) * 8, ems_dist=80.0)}) == {"tls_0": ADVANCE}
    # EMS gone: back to the plan at once (a green past 31 s is ended)
    assert pre.act({"tls_0": obs_of(2, 40.0, (0,) * 8)}) == {"tls_0": ADVANCE}
    with pytest.raises(ValueError, match="unknown signal controller"):
        make_signal_controller("actuated")
    with pytest.raises(ValueError, match="needs signal agents"):
        FixedSignalController().reset(context(()))


# --- config ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"min_green": 40.0}, "min_green <= signals.green <= signals.max_green"),
        ({"max_green": 20.0}, "min_green <= signals.green <= signals.max_green"),
        ({"decision_interval": 0.75}, "'signals.decision_interval' = 0.75 s is not a whole"),
        ({"all_red": 1.5}, "'signals.all_red' = 1.5 must be whole seconds"),
        ({"reward_queue_term": "length"}, "'signals.reward_queue_term' must be one of"),
        ({"v2i_range": 0.0}, "'signals.v2i_range' = 0.0 is outside"),
    ],
)
def test_bad_signal_settings_are_refused_naming_the_key(overrides, needle):
    with pytest.raises(ConfigError, match="signals") as e:
        load_scenario("paper_1x2_signals", overrides)
    assert needle in str(e.value)


def test_defaults_leave_the_paper_scenarios_and_their_hashes_as_they_were():
    from marl_ems.results import config_hash

    for name in ("paper_1x1", "paper_1x2"):
        manifest = ROOT / "train" / "policies" / name / "evaluation" / name / "manifest.json"
        cfg = load_scenario(name)
        assert not cfg.signals.agents and not cfg.agents.spat
        assert "agents" not in cfg.to_dict()["signals"] and "spat" not in cfg.to_dict()["agents"]
        assert config_hash(cfg) == json.loads(manifest.read_text())["config_hash"]
    on = load_scenario("paper_1x2_signals")
    assert on.signals.agents and on.demand.cross_inflow > 0
    assert config_from_dict(on.to_dict()) == on  # to_dict round-trips, new keys included


# --- real SUMO -------------------------------------------------------------------------------


def _tls_ids(env) -> list[str]:
    return [sg.tls_id for sg in env.files.geometry.signals]


def _states(tls_ids: list[str]) -> list[str]:
    import libsumo

    return [libsumo.trafficlight.getRedYellowGreenState(t) for t in tls_ids]


def _runs(seq: list[str]) -> list[tuple[str, int, int]]:
    """(state, first step, length) of each run of one link's states ('g' counts as 'G')."""
    out: list[tuple[str, int, int]] = []
    for i, c in enumerate(seq):
        c = "G" if c in "Gg" else c
        if out and out[-1][0] == c:
            out[-1] = (c, out[-1][1], out[-1][2] + 1)
        else:
            out.append((c, i, 1))
    return out


@pytest.mark.parametrize(
    ("scenario", "overrides"),
    [
        ("paper_1x2_signals", {}),
        (
            "paper_1x2_signals",
            {
                "all_red": 2.0,
                "min_green": 5.0,
                "max_green": 31.0,
                "decision_interval": 0.5,
                "signals.offset_2": 12.5,
            },
        ),  # fmt: skip
        ("paper_1x1_signals", {"min_green": 10.0, "decision_interval": 2.0}),
    ],
)
def test_safety_rules_hold_in_sumo_under_random_actions(make_env, scenario, overrides):
    env = make_env(scenario, end_on_clear=False, horizon=600, **overrides)
    sig, dt = env.cfg.signals, env.cfg.sim.step_length
    rng = np.random.default_rng(7)
    net = sumolib.net.readNet(str(env.files.net), withPrograms=True)
    for episode, p_advance in enumerate((0.5, 0.1)):
        env.reset(seed=episode)
        ids = _tls_ids(env)
        history = [_states(ids)]
        while env.agents:
            acts = {a: int(rng.random() < p_advance) for a in env.tls_agents}
            env.step(acts)
            history.append(_states(ids))
        for k, tls in enumerate(ids):
            node = net.getNode(tls)
            n_links = len(history[0][k])
            # no two conflicting links green at once
            for states in history:
                green = [i for i, c in enumerate(states[k]) if c == "G"]
                assert not any(node.areFoes(i, j) for i in green for j in green if i < j), states
            for link in range(n_links):
                runs = _runs([h[k][link] for h in history])
                for (c, start, n), (c2, _, _) in zip(runs, runs[1:], strict=False):
                    if c == "G":
                        assert c2 == "y", f"{tls} link {link}: green -> {c2} at step {start + n}"
                        if start > 0:  # began inside the episode: at least min_green
                            assert n * dt >= sig.min_green - 1e-9, (tls, link, start, n)
                        assert n * dt <= sig.max_green + 1e-9
                    if c == "y":
                        assert c2 == "r"
                        if start > 0:
                            assert n * dt == pytest.approx(sig.yellow)
            if sig.all_red:  # after every yellow, every link red for all_red
                for i in range(1, len(history)):
                    if "y" in history[i - 1][k] and "y" not in history[i][k]:
                        block = [h[k] for h in history[i : i + round(sig.all_red / dt)]]
                        if len(block) == round(sig.all_red / dt):
                            assert all(set(s) == {"r"} for s in block)
                            nxt = (
                                history[i + len(block)][k] if i + len(block) < len(history) else ""
                            )
                            assert not nxt or "G" in nxt


def test_always_advancing_gives_greens_of_exactly_min_green_and_counts_refusals(make_env):
    env = make_env("paper_1x1_signals", end_on_clear=False, horizon=200)
    env.reset(seed=0)
    ids = _tls_ids(env)
    link = env.files.geometry.intersections[0].link_indices[0]
    seq = [_states(ids)[0][link]]
    while env.agents:
        _, _, _, _, infos = env.step({"tls_0": 1})
        seq.append(_states(ids)[0][link])
    runs = _runs(seq)
    inner = [n for c, start, n in runs[1:-1] if c == "G"]
    assert inner and set(inner) == {14}  # 7 s at 0.5 s; every corridor green in between
    info = infos["tls_0"]
    # decisions at 1, 2, .. 6 s into each green are refused, the one at 7 s applied
    assert 6 * info["advances"] <= info["refused_advances"] <= 6 * info["advances"] + 6
    assert info["forced_advances"] == 0


def _run(make_env, controller: str, d: float, offset: float):
    env = make_env("paper_1x2_signals", end_on_clear=False, horizon=200,
                   **{"signals.offset_2": offset})  # fmt: skip
    obs, _ = env.reset(seed=1, options={"x_a": 1.0, "d": d})
    plan = env.start_plan
    ctrl = JointController(IdleController(), make_signal_controller(controller))
    ctrl.reset(EpisodeContext(env.cfg, tuple(env.cav_agents), plan.x_a, plan.d,
                              env.files.geometry.stop_line_gap, plan.cav_lanes,
                              tuple(env.tls_agents), env.signal_layouts()))  # fmt: skip
    link = env.files.geometry.intersections[1].link_indices[0]
    crossing, stopped, green_at = None, [], []
    while env.agents:
        obs, _, _, _, infos = env.step(ctrl.act(obs))
        snap = env.snapshot
        state = _states(_tls_ids(env))[1][link]  # signal 2's corridor link, from SUMO
        if state == "G" and not green_at:
            green_at.append(snap.time)
        for c in snap.crossings:
            if c.veh_id == "ems" and c.intersection == 1:
                crossing = (c.time, state)
        ems = snap.vehicles.get("ems")
        if ems is not None and -195.8 < ems.x < -20.0 and ems.speed < 0.5:
            stopped.append(snap.time)
    env.close()
    return crossing, stopped, infos["tls_1"], green_at


def test_preemption_extends_the_green_for_the_ems_vehicle(make_env):
    # d = 61: the EMS vehicle reaches stop line 2 after its plan green (0-31 s) has ended;
    # it is within v2i_range (195.8 + 61 <= 300 m) of signal 2 from t0
    fixed_cross, fixed_stops, fixed_info, _ = _run(make_env, "fixed", 61.0, 0.0)
    assert fixed_stops and fixed_cross[0] > 68.0  # stopped at red, crossed at the next green
    assert fixed_info["preemptions"] == 0
    cross, stops, info, _ = _run(make_env, "preempt", 61.0, 0.0)
    assert cross[1] == "G" and 31.0 < cross[0] < 60.0 and not stops  # green held on arrival
    assert info["green_extensions"] == 1 and info["preemptions"] == 1


def test_preemption_gives_an_early_green_for_the_ems_vehicle(make_env):
    # offset_2 = 20: at t0 signal 2 is 17 s into the cross street's green (past min green 7 s),
    # so the plan's corridor green there begins at 20 s (14 s + the 6 s yellow). Preempt: the
    # EMS vehicle is in range from t0 (195.8 + 16 <= 300 m); the first decision (1 s: the
    # green is 17.5 s old at the reset, decisions at whole seconds of it) cuts the cross green,
    # the yellow runs 1-7 s, the corridor is green from 7 s.
    fixed_cross, fixed_stops, _, fixed_green = _run(make_env, "fixed", 16.0, 20.0)
    assert fixed_green[0] == pytest.approx(20.5) and fixed_stops  # the plan; it had to stop
    cross, stops, info, green = _run(make_env, "preempt", 16.0, 20.0)
    assert green[0] == pytest.approx(7.5)  # first read after the switch at 7 s
    assert info["early_greens"] == 1 and not stops and cross[1] == "G"
    assert cross[0] < fixed_cross[0] - 5.0


def test_fixed_controller_reproduces_sumos_plan_step_for_step(make_env):
    def trace(agents: bool, **kw):
        env = make_env("paper_1x2_signals", end_on_clear=False, horizon=300,
                       **{"signals.agents": agents}, **kw)  # fmt: skip
        obs, _ = env.reset(seed=5, options={"x_a": 1.0, "d": 16.0})
        ctrl = None
        if agents:
            plan = env.start_plan
            ctrl = FixedSignalController()
            ctrl.reset(EpisodeContext(env.cfg, tuple(env.cav_agents), plan.x_a, plan.d, 0.0,
                                      plan.cav_lanes, tuple(env.tls_agents),
                                      env.signal_layouts()))  # fmt: skip
        out = []
        while env.agents:
            obs = env.step(ctrl.act(obs) if ctrl else {})[0]
            s = env.snapshot
            out.append((s.signals, sorted((k, v.x, v.speed) for k, v in s.vehicles.items())))
        env.close()
        return out

    for kw in ({}, {"signals.offset_2": 10.0, "all_red": 2.0}):
        plan, fixed = trace(False, **kw), trace(True, **kw)
        assert {s for s, _ in plan} >= {("G", "G"), ("y", "y"), ("r", "r")} or kw
        assert plan == fixed


def test_parallel_api_and_aec_with_both_kinds(make_env):
    from pettingzoo.test import api_test, parallel_api_test
    from pettingzoo.utils.conversions import parallel_to_aec

    env = make_env("paper_1x2_signals")
    assert env.possible_agents == ["cav_0", "tls_0", "tls_1"]
    assert env.action_space("tls_0").n == 2 and env.action_space("cav_0").shape == (1,)
    assert env.observation_space("tls_1").shape == (24,)
    assert env.observation_space("cav_0").shape == (10,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=300)
    env.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # the one recommendation heterogeneous kinds cannot follow, by design
        warnings.filterwarnings("ignore", "Agents have different observation space sizes")
        warnings.filterwarnings("ignore", "Observations are different shapes")
        api_test(parallel_to_aec(make_env("paper_1x1_signals", all_red=1.0)), num_cycles=300)


def test_parallel_seed_test_over_traci(make_env):
    from pettingzoo.test import parallel_seed_test

    # two envs in one process: traci (libsumo runs one simulation per process)
    parallel_seed_test(lambda: make_env("paper_1x1_signals", backend="traci"))


def test_traci_reads_the_same_detectors_as_libsumo(make_env):
    envs = [
        make_env("paper_1x2_signals", backend=b, end_on_clear=False) for b in ("libsumo", "traci")
    ]
    for env in envs:
        env.reset(seed=3, options={"x_a": 16.0, "d": 31.0})
    rng = np.random.default_rng(0)
    for _ in range(120):
        acts = {a: int(rng.random() < 0.3) for a in envs[0].tls_agents}
        outs = [env.step(acts) for env in envs]
        assert envs[0].snapshot.lane_areas == envs[1].snapshot.lane_areas
        for a in envs[0].possible_agents:
            np.testing.assert_array_equal(outs[0][0][a], outs[1][0][a])
            assert outs[0][1][a] == outs[1][1][a]
    assert any(sum(la.halting) for la in envs[0].snapshot.lane_areas)


_TRAJECTORY = """
import hashlib, json, numpy as np
from marl_ems.ems_corridor_v0 import EmsCorridorEnv
env = EmsCorridorEnv("paper_1x2_signals", end_on_clear=False, horizon=300, spat=True)
obs, _ = env.reset(seed=11)
rng = np.random.default_rng(11)
h = hashlib.sha256()
while env.agents:
    acts = {a: int(rng.random() < 0.3) for a in env.tls_agents}
    acts["cav_0"] = np.array([rng.uniform(-1, 1)], dtype=np.float32)
    obs, rew, term, trunc, infos = env.step(acts)
    for a in env.possible_agents:
        h.update(obs[a].tobytes()); h.update(repr(rew[a]).encode())
summary = infos["tls_0"]["episode_summary"]
print(json.dumps({"hash": h.hexdigest(), "summary": summary}))
"""


def test_determinism_with_both_kinds_in_separate_processes():
    a, b = (json.loads(run_python(_TRAJECTORY).strip().splitlines()[-1]) for _ in range(2))
    assert a == b
    assert a["summary"]["advances"] > 0 and a["summary"]["cross_delay"] > 0


def test_infos_and_summary_sums_match_the_snapshots(make_env):
    env = make_env("paper_1x2_signals", end_on_clear=False, horizon=240, record=True)
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    while env.agents:
        _, rewards, _, _, infos = env.step({a: int(rng.random() < 0.4) for a in env.tls_agents})
    snaps = env.episode_snapshots[1:]  # sums run over steps, not the reset
    lanes = env.cfg.network.lanes
    summary = infos["tls_0"]["episode_summary"]
    for k, a in enumerate(env.tls_agents):
        las = [s.lane_areas[k] for s in snaps]
        assert infos[a]["queue"] == sum(sum(la.halting) for la in las)
        assert infos[a]["cross_queue"] == sum(sum(la.halting[2 * lanes :]) for la in las)
        stopped = 0.5 * sum(sigk.cross_halting(la.halting, lanes) for la in las)  # veh s
        assert infos[a]["cross_delay"] == pytest.approx(stopped) and stopped > 0
        # the last step's reward, recomputed from its snapshot by the pure function
        la, ems = snaps[-1].lane_areas[k], snaps[-1].vehicles.get("ems")
        stop_x = env.files.geometry.intersections[k].stop_line_x
        in_range = sigk.ems_approach(None if ems is None else ems.x, stop_x, 300.0) is not None
        want = sigk.signal_reward(
            ems.speed if in_range else None, sum(la.halting),
            sigk.cross_halting(la.halting, lanes), 1.0, 0.1, 0.1,
        )  # fmt: skip
        assert rewards[a] == pytest.approx(want)
    for key in ("advances", "refused_advances", "cross_delay", "queue", "preemptions"):
        assert summary[key] == pytest.approx(sum(infos[a][key] for a in env.tls_agents))
    assert summary["cross_delay"] > 0 and summary["advances"] > 0


def test_signal_actions_are_checked_only_when_read(make_env):
    env = make_env("paper_1x1_signals")
    _, infos = env.reset(seed=0)
    assert not infos["tls_0"]["decides"]  # 0.5 s into the green: the next step does not read
    _, _, _, _, infos = env.step({"tls_0": 7})  # not read, not checked
    assert infos["tls_0"]["decides"]
    for bad in (7, 0.5, np.array([1, 1]), "advance"):
        with pytest.raises(ActionError, match="tls_0"):
            env.step({"tls_0": bad})
    env.step({"tls_0": np.array([1])})  # read at 1 s into the green: refused (min green)
    _, _, _, _, infos = env.step({"tls_0": np.int64(1), "cav_0": None})  # 1.5 s: not read
    assert infos["tls_0"]["refused_advances"] == 1 and infos["tls_0"]["decides"]
    # a bool is not an advance (issue 22): True, np.True_ and a bool array are refused
    for bad in (True, False, np.bool_(True), np.array([True])):
        with pytest.raises(ActionError, match=r"tls_0: .* is not 0 \(keep\) or 1 \(advance\)"):
            env.step({"tls_0": bad})
    _, _, _, _, infos = env.step({"tls_0": 1})  # 2 s: read, and refused (min green)
    assert infos["tls_0"]["refused_advances"] == 2 and infos["tls_0"]["advances"] == 0


def test_spat_observation_under_the_plan_and_under_signal_agents(make_env):
    env = make_env("paper_1x2", spat=True)
    obs, _ = env.reset(seed=0, options={"x_a": 40.0, "d": 60.0})
    assert env.observation_space("cav_0").shape == (12,)
    assert env.observation_features[10:] == ("sig_next", "t_switch")
    # before stop line 1, green since t0, the plan's switch at 31 s; the reset is at 0.5 s
    np.testing.assert_allclose(obs["cav_0"][10:], [1.0, (31.0 - 0.5) / SPAT_SCALE_S], rtol=1e-6)
    hold = {"cav_0": np.array([-1.0], dtype=np.float32)}  # stays before stop line 1
    for _ in range(70):  # to 35.5 s: yellow until 37 s
        obs = env.step(hold)[0]
    np.testing.assert_allclose(obs["cav_0"][10:], [0.5, 1.5 / SPAT_SCALE_S], rtol=1e-5)
    for _ in range(4):  # 37.5 s: red until the corridor's next green at 74 s
        obs = env.step(hold)[0]
    np.testing.assert_allclose(obs["cav_0"][10:], [0.0, 36.5 / SPAT_SCALE_S], rtol=1e-5)
    env.close()
    env = make_env("paper_1x2_signals", spat=True)
    obs, _ = env.reset(seed=0, options={"x_a": 40.0, "d": 60.0})
    # under signal agents: the earliest change, the rest of the minimum green (7 - 0.5 s)
    np.testing.assert_allclose(obs["cav_0"][10:], [1.0, 6.5 / SPAT_SCALE_S], rtol=1e-6)
    for _ in range(20):
        obs = env.step({"tls_0": 0, "tls_1": 0, **hold})[0]
    assert obs["cav_0"][10] == 1.0 and obs["cav_0"][11] == 0.0  # past min green: any moment


def test_signal_layouts_from_the_net(make_env):
    env = make_env("paper_1x2_signals", all_red=2.0)
    env.reset(seed=0)
    lay0, lay1 = env.signal_layouts()
    assert lay0.kinds == (G, Y, R, G, Y, R) and lay0.corridor_green == 3
    assert lay0.serves[0] == (2, 3) and lay0.serves[3] == (0, 1)
    assert lay0.downstream == ((1, 0), None, None, None)  # the corridor feeds signal 2
    assert lay1.downstream == (None, (0, 1), None, None)  # the opposite direction feeds 1
    assert lay1.stop_line_x == pytest.approx(-195.8) and lay0.capacity == 24
    assert env.observation_space("tls_0").shape == (26,)
    add = env.files.additional.read_text()
    # every lane of every approach vehicles can enter: not the corridor's opposite direction
    assert add.count("<laneAreaDetector") == 12 and 'lane="top1B0_1"' in add
    assert 'lane="B0A0_0"' not in add and lay0.capacity == 24
    assert [sg.entered for sg in env.files.geometry.signals] == [(True, False, True, True)] * 2
    assert math.isclose(lay0.vehicles_at_full, 35.0)


def test_signal_agents_outputs_on_a_hand_built_snapshot():
    from marl_ems.network import build_scenario
    from marl_ems.sim import Snapshot, VehicleState
    from marl_ems.sim.adapter import LaneAreas

    cfg = load_scenario("paper_1x1_signals")
    sa = sigk.SignalAgents(cfg, ActionError)
    geometry = build_scenario(cfg).geometry  # the files only; no SUMO runs
    halting = (4, 2, 0, 0, 3, 1, 0, 5)
    occ = (40.0, 20.0, 0.0, 0.0, 10.0, 5.0, 0.0, 30.0)
    ems = VehicleState(x=150.0, speed=10.0, lane=0, lane_id="left0A0_0")
    snap = Snapshot(1.0, {"ems": ems}, ("G",), (), (), 0, (), (), (), (LaneAreas(halting, occ),))
    from marl_ems.agents import Control, Episode

    # corridor green since t0
    ep = Episode(cfg=cfg, geometry=geometry, rng=np.random.default_rng(0), plan=None,
                 info={"d": 60.0}, snapshot=snap, tls_start=((2, 0.0),))  # fmt: skip
    obs = sa.reset(ep)
    want = sigk.signal_observation(2, 0.5, halting, occ, 150.0, 0, 4, 60.0, 24, 300.0, 2)
    np.testing.assert_allclose(obs["tls_0"], want, rtol=1e-6)
    rewards: dict[str, float] = {}
    sa.after_step(ep)
    sa.outputs(ep, rewards)
    # 1.0 x 10 m/s - 0.1 x 15 halting - 0.1 x 9 halting on the cross street
    assert rewards["tls_0"] == pytest.approx(10.0 - 1.5 - 0.9)
    assert sa.sums(0) == {"cross_delay": 9 * 0.5, "cross_queue": 9, "queue": 15}
    info = sa.infos()["tls_0"]
    assert info["phase"] == 2 and info["decides"] and info["d"] == 60.0
    assert sa.infos()["tls_0"] is info  # nothing changed: the same dict again
    with pytest.raises(ActionError, match="tls_0"):
        sa.apply({"tls_0": 3}, ep, Control(lambda k, p: None))  # a decision step: read, checked


def test_detector_layout_spreads_values_with_zeros_where_no_detector():
    from marl_ems.sim.reading import detector_layout as _detector_layout

    ids, spread = _detector_layout(("a", "b", "c", "d"), (True, False, False, True))
    assert ids == ("a", "d") and spread((7, 9, 0)) == (7, 0, 0, 9)


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ("  min_green: 7.0", "  min_gren: 7.0", "unknown key 'signals.min_gren'"),
        ("  agents: true ", "  agents: yes please ", "'signals.agents' must be true or false"),
        ("agents:\n  num_cavs", "agents:\n  spat: 1\n  num_cavs", "'agents.spat' must be true"),
    ],
)
def test_a_bad_signal_key_in_a_file_names_the_file_and_the_key(tmp_path, old, new, needle):
    text = (ROOT / "scenarios" / "paper_1x2_signals.yaml").read_text()
    assert old in text
    p = tmp_path / "s.yaml"
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    assert needle in str(e.value) and str(p) in str(e.value)
