from __future__ import annotations

import math

import pytest

from marl_ems.config import ConfigError, load_scenario
from marl_ems.start_state import EMS_ID, plan_start


def test_paper_named_settings_hit_queue_slots_exactly():
    cfg = load_scenario("paper_1x2")
    plan = plan_start(cfg, 1.0, 16.0)
    assert plan.x_a == (1.0,) and plan.d == 16.0
    plan = plan_start(cfg, 40.0, 8.5)
    assert plan.d == 8.5 and plan.x_a == (38.5,)  # 40 snaps to slot 5: 1 + 5 * 7.5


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
    plan = plan_start(cfg, -191.0, 8.5)
    cav = next(s for s in plan.spawns if s.veh_id == "cav_0")
    # z = 195.8 m; slot 1 of intersection 2 is 8.5 m before stop line 2: x = -187.3
    assert cav.route == "corridor_from2" and cav.x == pytest.approx(-187.3)
    assert cav.depart_pos == pytest.approx(175.0 - 8.5)
    assert plan.x_a == (pytest.approx(-187.3),)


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
