from __future__ import annotations

import math

import pytest

from marl_ems.config import ConfigError, load_scenario
from marl_ems.start_state import EMS_ID, plan_start, slot_and_shift


def test_paper_named_settings_hit_queue_slots_exactly():
    cfg = load_scenario("paper_1x2")
    plan = plan_start(cfg, 1.0, 16.0)
    assert plan.x_a == (1.0,) and plan.d == 16.0
    plan = plan_start(cfg, 40.0, 8.5)
    assert plan.d == 8.5 and plan.x_a == (40.0,)  # slot 5 (1 + 5 * 7.5 = 38.5) + 1.5 m


def test_queue_layout_and_ids():
    cfg = load_scenario("paper_1x2")
    plan = plan_start(cfg, 38.5, 61.0)
    by_id = {s.veh_id: s for s in plan.spawns}
    # 12 slots x 2 lanes upstream + 4 x 2 downstream
    assert len(plan.spawns) == 12 * 2 + 4 * 2
    assert by_id[EMS_ID].lane == 0 and by_id[EMS_ID].x == 61.0 and by_id[EMS_ID].vtype == "ems"
    assert by_id["cav_0"].lane == 1 and by_id["cav_0"].x == 38.5
    assert by_id["cav_0"].depart_pos == pytest.approx(175.0 - 38.5)
    # jam spacing 7.5 m in each lane
    lane1 = sorted(s.x for s in plan.spawns if s.lane == 1 and s.route == "corridor")
    assert lane1 == pytest.approx([1.0 + 7.5 * k for k in range(12)])


def test_negative_x_a_goes_to_the_queue_of_intersection_2():
    cfg = load_scenario("paper_1x2")
    plan = plan_start(cfg, -187.3, 8.5)
    cav = next(s for s in plan.spawns if s.veh_id == "cav_0")
    # z = 195.8 m; slot 1 of intersection 2 is 8.5 m before stop line 2: x = -187.3
    assert cav.route == "corridor_from2" and cav.x == pytest.approx(-187.3)
    assert cav.depart_pos == pytest.approx(175.0 - 8.5)
    assert plan.x_a == (pytest.approx(-187.3),)


@pytest.mark.parametrize(
    ("dist", "expected"),
    [
        (16.0, (2, 0.0)),  # on slot 2: 1 + 2 * 7.5
        (4.8, (0, 3.8)),  # between slots 0 (1 m) and 1 (8.5 m): the nearer one, shifted 3.8
        (8.4, (0, 7.4)),  # floor, not round: slot 0 although slot 1 is nearer
        (0.4, (0, -0.6)),  # before the first slot: slot 0 moved forward
        (85.0, (11, 1.5)),  # behind the last slot (83.5 m), within half a slot
        (195.8 - 187.3, (1, 0.0)),  # float noise of -(z - dist) counts as on the slot
    ],
)
def test_slot_and_shift_hand_values(dist, expected):
    k, shift = slot_and_shift(dist, 1.0, 7.5, 12)
    assert k == expected[0] and shift == pytest.approx(expected[1], abs=1e-9)
    if expected[1] == 0.0:
        assert shift == 0.0  # exactly: an on-slot request leaves the queue unshifted


@pytest.mark.parametrize("scenario", ["paper_1x1", "paper_1x2"])
def test_requests_on_slots_give_the_unshifted_queues(scenario):
    """Every slot pair (all that training samples, every on-slot grid value): each vehicle
    stands bit-exactly on its slot, as the snapping start state always had them."""
    cfg = load_scenario(scenario)
    z, length = cfg.stop_line_gap, cfg.network.approach_length
    for x_a in cfg.cav_slot_xs():
        for d in cfg.ems_slot_xs():
            plan = plan_start(cfg, x_a, d)
            assert plan.d == d and plan.x_a == (round(x_a, 6),)
            # spawns in order: queue, lane, slot
            expected = [
                (round(dist if q == 0 else -(z - dist), 6), round(length - dist, 6))
                for q, n in ((0, 12), (1, cfg.demand.downstream_queue_slots))
                for _lane in range(2)
                for dist in (cfg.upstream_slot_x(k) for k in range(n))
            ]
            assert [(s.x, s.depart_pos) for s in plan.spawns] == expected


def test_cav_between_slots_stands_where_asked_and_only_its_lane_shifts():
    cfg = load_scenario("paper_1x2")
    plan = plan_start(cfg, -191.0, 8.5)  # the paper's Fig. 12: 4.8 m before stop line 2
    by_id = {s.veh_id: s for s in plan.spawns}
    assert by_id["cav_0"].x == -191.0 and plan.x_a == (-191.0,)
    assert by_id["cav_0"].depart_pos == pytest.approx(175.0 - 4.8)
    # the CAV's lane of the queue before intersection 2 moved back 3.8 m, 7.5 m apart
    down1 = sorted(s.x for s in plan.spawns if s.route == "corridor_from2" and s.lane == 1)
    assert down1 == pytest.approx([-191.0, -183.5, -176.0, -168.5])
    # the other lane there and both lanes before intersection 1 stay on the slots
    down0 = sorted(s.x for s in plan.spawns if s.route == "corridor_from2" and s.lane == 0)
    assert down0 == pytest.approx([-194.8, -187.3, -179.8, -172.3])
    for lane in (0, 1):
        up = sorted(s.x for s in plan.spawns if s.route == "corridor" and s.lane == lane)
        assert up == [1.0 + 7.5 * k for k in range(12)]


def test_ems_between_slots_stands_where_asked():
    cfg = load_scenario("paper_1x1")
    plan = plan_start(cfg, 1.0, 20.0)  # slot 2 (16 m) + 4 m
    assert plan.d == pytest.approx(20.0) and plan.x_a == (1.0,)
    lane0 = sorted(s.x for s in plan.spawns if s.lane == 0)
    assert lane0 == pytest.approx([5.0 + 7.5 * k for k in range(12)])
    assert next(s for s in plan.spawns if s.veh_id == EMS_ID).x == pytest.approx(20.0)
    lane1 = sorted(s.x for s in plan.spawns if s.lane == 1)
    assert lane1 == [1.0 + 7.5 * k for k in range(12)]


def test_spaced_cavs_shift_with_cav_0():
    cfg = load_scenario("paper_1x2", {"num_cavs": 3, "cav_spacing_slots": 2})
    plan = plan_start(cfg, 4.0, 16.0)  # slot 0 + 3 m
    assert plan.x_a == pytest.approx((4.0, 19.0, 34.0))


def test_x_a_past_stop_line_2_raises():
    # -197 m is 1.2 m past stop line 2 (z = 195.8): nowhere to stand (snapping used to move it)
    with pytest.raises(ConfigError, match="outside the queue before intersection 2"):
        plan_start(load_scenario("paper_1x2"), -197.0, 16.0)


def test_several_cavs_are_spaced():
    cfg = load_scenario("paper_1x2", {"num_cavs": 3, "cav_spacing_slots": 2})
    plan = plan_start(cfg, 1.0, 16.0)
    assert plan.x_a == (1.0, 16.0, 31.0)


def test_spaced_cavs_beyond_the_queue_stay_out_and_are_counted():
    cfg = load_scenario("paper_1x2", {"num_cavs": 3, "cav_spacing_slots": 2})
    plan = plan_start(cfg, -194.8, 16.0)  # the front slot of the 4-slot queue before int. 2
    assert plan.x_a[0] == pytest.approx(-194.8) and plan.x_a[1] == pytest.approx(-179.8)
    assert math.isnan(plan.x_a[2]) and plan.overflow == 1
    assert sum(s.vtype == "cav" for s in plan.spawns) == 2


@pytest.mark.parametrize(("x_a", "d"), [(1.0, 200.0), (100.0, -5.0), (-400.0, 10.0)])
def test_impossible_settings_raise(x_a, d):
    with pytest.raises(ConfigError):
        plan_start(load_scenario("paper_1x2"), x_a, d)


def test_downstream_cav_in_1x1_raises():
    with pytest.raises(ConfigError, match="downstream of intersection 1"):
        plan_start(load_scenario("paper_1x1"), -10.0, 16.0)
