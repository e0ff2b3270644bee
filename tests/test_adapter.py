"""The simulation adapter against real SUMO: detectors, signals, constants."""

from __future__ import annotations

import pytest

from marl_ems.config import load_scenario
from marl_ems.network import build_scenario
from marl_ems.sim import SumoSimulation
from marl_ems.sim import adapter as adapter_mod
from marl_ems.start_state import plan_start


def test_protocol_constants_match_traci():
    import traci.constants as tc

    for name in ("VAR_SPEED", "VAR_LANE_ID", "VAR_LANEPOSITION", "VAR_LEADER", "VAR_FOLLOWER"):
        assert getattr(adapter_mod, name) == getattr(tc, name), name


@pytest.fixture
def sim_1x2():
    cfg = load_scenario("paper_1x2", {"end_on_clear": False})
    sim = SumoSimulation(cfg, build_scenario(cfg))
    yield cfg, sim
    sim.close()


def test_every_queued_vehicle_crosses_stop_line_1_once_in_order(sim_1x2):
    cfg, sim = sim_1x2
    plan = plan_start(cfg, 38.5, 61.0)
    snaps = [sim.reset(0, plan)] + [sim.step({}) for _ in range(120)]
    crossings = [c for s in snaps for c in s.crossings if c.intersection == 0]
    ids = [c.veh_id for c in crossings]
    assert len(ids) == len(set(ids))  # never twice
    for lane in (0, 1):
        queued = [s.veh_id for s in plan.spawns if s.route == "corridor" and s.lane == lane]
        crossed = [c.veh_id for c in crossings if c.lane == lane and c.veh_id in queued]
        # SUMO keeps lane order in the queue: front first (lane changes may drop some)
        assert crossed == [v for v in queued if v in crossed]
        assert len(crossed) >= 8
    # crossing times lie inside the step in which they are reported
    for s_prev, s in zip(snaps, snaps[1:], strict=False):
        for c in s.crossings:
            assert s_prev.time - 1e-9 < c.time <= s.time + 1e-9


def test_signals_follow_the_plan_from_t0(sim_1x2):
    cfg, sim = sim_1x2
    snaps = [sim.reset(0, plan_start(cfg, 1.0, 16.0))] + [sim.step({}) for _ in range(160)]
    state = {s.time: s.signals[0] for s in snaps}
    assert state[0.5] == "G" and state[30.5] == "G"
    assert state[31.5] == "y" and state[36.5] == "y"
    assert state[37.5] == "r" and state[73.5] == "r"
    assert state[74.5] == "G"


def test_offset_of_intersection_2():
    cfg = load_scenario("paper_1x2", {"offset_2": 10.0})
    sim = SumoSimulation(cfg, build_scenario(cfg))
    try:
        snaps = [sim.reset(0, plan_start(cfg, 1.0, 16.0))] + [sim.step({}) for _ in range(100)]
    finally:
        sim.close()
    state = {s.time: s.signals[1] for s in snaps}
    # 10 s before its corridor green: the cross street's yellow ends at 10 s ... red until then
    assert state[0.5] == "r" and state[9.5] == "r" and state[10.5] == "G" and state[30.5] == "G"
    assert state[40.5] == "G" and state[41.5] == "y"


def test_snapshot_matches_sumo_getters_every_step(sim_1x2):
    """The lean read (lane index from the lane id, x from the lane table, neighbours from
    subscriptions) agrees with SUMO's own getters in every step, lane changes included."""
    import libsumo

    cfg, sim = sim_1x2
    snaps = [sim.reset(3, plan_start(cfg, 20.0, 60.0))]
    lanes_seen = set()
    for k in range(240):
        snap = sim.step({"cav_0": -3.0 if k < 40 else None})
        for vid, st in snap.vehicles.items():
            lane_id = libsumo.vehicle.getLaneID(vid)
            assert st.lane_id == lane_id
            assert st.lane == libsumo.vehicle.getLaneIndex(vid)
            x = sim.geometry.lane_x0[lane_id] - libsumo.vehicle.getLanePosition(vid)
            assert st.x == pytest.approx(x, abs=1e-9)
            assert st.speed == pytest.approx(libsumo.vehicle.getSpeed(vid), abs=1e-12)
            lanes_seen.add((vid, st.lane))
        cav = snap.vehicles.get("cav_0")
        if cav is not None:
            lead = libsumo.vehicle.getLeader("cav_0", cfg.agents.sensor_range)
            if lead is None or not lead[0]:
                assert cav.leader_gap is None
            else:
                assert cav.leader_gap == pytest.approx(lead[1])
                assert cav.leader_speed == pytest.approx(libsumo.vehicle.getSpeed(lead[0]))
            fol = libsumo.vehicle.getFollower("cav_0", cfg.agents.sensor_range)
            if not fol[0]:
                assert cav.follower_gap is None
            else:
                assert cav.follower_gap == pytest.approx(fol[1])
        snaps.append(snap)
    assert ("ems", 1) in lanes_seen  # the EMS vehicle changed lanes: the index followed it
