"""The oracle against an event model of every vehicle (issue 12): in no setting of either grid,
nor of a dense set of its own, does the oracle's EMS vehicle pass a vehicle the model has ahead of
it, change lanes other than into the CAV's gap, or make anyone pass their leader; its times are
those of its paths, and no other change point gives the EMS vehicle an earlier time.

The event model is separate from the oracle's code: every vehicle that ``plan_start`` places gets
a piecewise-linear path x(t) on [0, HORIZON] (stand until l / w, then U; the CAV until the
oracle's release), limited by its leader by a pointwise max (it cannot pass it). Two piecewise-
linear paths are compared exactly at the union of their breakpoints.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_ems.config import JUNCTION_CROSSING_M, ScenarioConfig, load_scenario
from marl_ems.oracle import OraclePlan, oracle_plan, oracle_times
from marl_ems.start_state import EMS_ID, cav_id, plan_start

HORIZON = 60.0  # s: every modelled vehicle has left the corridor by then
TOL = 1e-6  # m or s

Path = list[tuple[float, float]]  # (t, x) on [0, HORIZON], t increasing


def at(path: Path, t: np.ndarray | float) -> np.ndarray:
    ts, xs = zip(*path, strict=True)
    return np.interp(t, ts, xs)


def standing_then(x0: float, t_go: float, speed: float) -> Path:
    t_go = min(max(t_go, 0.0), HORIZON)
    return _clean([(0.0, x0), (t_go, x0), (HORIZON, x0 - speed * (HORIZON - t_go))])


def line_from(t0: float, x0: float, speed: float) -> Path:
    """Free from (t0, x0) on; before t0 only as a placeholder (callers compare from t0)."""
    return _clean([(0.0, x0), (t0, x0), (HORIZON, x0 - speed * (HORIZON - t0))])


def _clean(path: Path) -> Path:
    """Drop points that do not move time on (a zero-length stand, a repeated breakpoint)."""
    out: Path = []
    for t, x in path:
        if not out or t > out[-1][0] + 1e-12:
            out.append((t, x))
    return out


def pl_max(f: Path, g: Path) -> Path:
    """Pointwise max of two paths (the follower f held behind its leader g)."""
    ts = sorted({t for t, _ in f} | {t for t, _ in g})
    out: Path = []
    for t0, t1 in zip(ts, ts[1:], strict=False):
        a0, a1 = at(f, t0) - at(g, t0), at(f, t1) - at(g, t1)
        out.append((t0, max(at(f, t0), at(g, t0))))
        if a0 * a1 < 0:  # they cross inside (t0, t1)
            tc = t0 + (t1 - t0) * a0 / (a0 - a1)
            out.append((tc, float(at(f, tc))))
    out.append((ts[-1], max(at(f, ts[-1]), at(g, ts[-1]))))
    return _clean([(t, float(x)) for t, x in out])


def min_gap(behind: Path, ahead: Path, t_lo: float, t_hi: float) -> float:
    """min of behind(t) - ahead(t) over [t_lo, t_hi] (exact for piecewise-linear paths)."""
    ts = {t for t, _ in behind} | {t for t, _ in ahead}
    grid = np.array(sorted({t_lo, t_hi} | {t for t in ts if t_lo < t < t_hi}))
    return float(np.min(at(behind, grid) - at(ahead, grid)))


def first_time_at(path: Path, x: float) -> float:
    xs = at(path, np.array([t for t, _ in path]))
    for (t0, _), (t1, _), x0, x1 in zip(path, path[1:], xs, xs[1:], strict=False):
        if x1 <= x <= x0 and x0 > x1:
            return t0 + (t1 - t0) * (x0 - x) / (x0 - x1)
    raise AssertionError(f"the path never reaches x = {x}")


def extend(path: tuple[tuple[float, float], ...]) -> Path:
    """The oracle's path (to its last end) continued at its last speed to HORIZON."""
    (t0, x0), (t1, x1) = path[-2], path[-1]
    speed = (x0 - x1) / (t1 - t0)
    return _clean([*path, (HORIZON, x1 - speed * (HORIZON - t1))])


class EventModel:
    """Every placed vehicle on its schedule; lanes front first; the EMS vehicle excluded."""

    def __init__(self, cfg: ScenarioConfig, x_a: float, d: float, plan: OraclePlan):
        sw, z = cfg.shockwave, cfg.stop_line_gap
        self.U, self.V, self.w = sw.U, sw.V, sw.w
        start = plan_start(cfg, x_a, d)
        spawns = {s.veh_id: s for s in start.spawns}
        self.d, self.x_a = spawns[EMS_ID].x, spawns[cav_id(0)].x
        self.lanes: dict[int, list[str]] = {}
        self.start: dict[str, float] = {}
        self.paths: dict[str, Path] = {}
        for s in sorted(start.spawns, key=lambda s: s.x):
            l_stop = s.x + z if s.route == "corridor_from2" else s.x
            self.start[s.veh_id] = l_stop / self.w
            if s.veh_id == EMS_ID:
                continue
            lane = self.lanes.setdefault(s.lane, [])
            go = self.start[s.veh_id]
            if s.veh_id == cav_id(0):
                go = plan.cav_release
            free = standing_then(s.x, go, self.U)
            self.paths[s.veh_id] = pl_max(free, self.paths[lane[-1]]) if lane else free
            lane.append(s.veh_id)
        self.x0 = {s.veh_id: s.x for s in start.spawns}

    def ahead(self, lane: int, x: float) -> list[str]:
        return [v for v in self.lanes[lane] if self.x0[v] < x]

    def ems_given(self, x_c: float, t_c: float, right: Path) -> Path:
        """The EMS vehicle's earliest path after a change at (x_c, t_c) behind the left-lane
        vehicles ahead of the CAV."""
        path = line_from(t_c, x_c, self.V)
        for v in self.ahead(1, self.x_a):
            path = pl_max(path, self.paths[v])
        before = [(t, x) for t, x in right if t < t_c]
        return _clean([*before, (t_c, x_c), *[(t, x) for t, x in path if t > t_c]])

    def ems_right(self) -> Path:
        """The EMS vehicle without a change: M3 (its platoon at U when a queue-1 vehicle stands
        ahead of it), else free at V behind the right lane."""
        leaders = self.ahead(0, self.d)
        platoon = any(self.x0[v] >= 0 for v in leaders)
        path = standing_then(self.d, self.d / self.w, self.U if platoon else self.V)
        for v in leaders:
            path = pl_max(path, self.paths[v])
        return path


def settings(name: str) -> list[tuple[float, float]]:
    cfg = load_scenario(name)
    ev = cfg.evaluation
    own = [
        (x, d)
        for x in [*cfg.cav_slot_xs(), 4.8, 40.0, 60.0]
        + ([-191.0, -183.0] if cfg.network.intersections == 2 else [])
        for d in [*cfg.ems_slot_xs(), 60.0, 27.0]
    ]
    return [tuple(map(float, s)) for s in [*ev.grid, *ev.held_out, *own]]  # type: ignore[misc]


CASES = [(name, s) for name in ("paper_1x1", "paper_1x2") for s in settings(name)]


@pytest.fixture(scope="module")
def cfgs() -> dict[str, ScenarioConfig]:
    return {name: load_scenario(name) for name in ("paper_1x1", "paper_1x2")}


def test_the_dense_set_covers_both_queues_and_every_right_lane_slot(cfgs):
    for name, cfg in cfgs.items():
        xs = {x for n, (x, _) in CASES if n == name}
        ds = {d for n, (_, d) in CASES if n == name}
        assert set(cfg.ems_slot_xs()) <= ds
        assert set(cfg.cav_slot_xs()) <= xs
        assert any(x < 0 for x in xs) == (cfg.network.intersections == 2)


@pytest.mark.parametrize(("name", "setting"), CASES)
def test_oracle_is_feasible_in_the_event_model(cfgs, name, setting):
    cfg = cfgs[name]
    start = plan_start(cfg, *setting)
    x_a, d = start.x_a[0], start.d
    plan = oracle_plan(cfg, x_a, d)
    row = oracle_times(cfg, x_a, d)
    m = EventModel(cfg, x_a, d, plan)
    ems = extend(plan.ems_path)
    cav = m.paths[cav_id(0)]
    t_ev = row["T_ev"]

    # the rows are the paths' times (the CAV's from the event model, given the release)
    for k, x_end in enumerate(plan.ends, start=1):
        assert row[f"T_ev_{k}"] == pytest.approx(first_time_at(ems, x_end), abs=TOL)
        if x_a > x_end:
            assert row[f"T_cav_{k}"] == pytest.approx(first_time_at(cav, x_end), abs=TOL)
        else:
            assert math.isnan(row[f"T_cav_{k}"])
    # the EMS vehicle: at d until its start wave, never faster than V, never backwards
    ts = np.array([t for t, _ in ems])
    xs = at(ems, ts)
    assert np.all(np.diff(xs) <= TOL)
    speeds = -np.diff(xs) / np.maximum(np.diff(ts), 1e-12)
    assert np.all(speeds <= m.V + TOL)
    assert float(at(ems, d / m.w)) == pytest.approx(d, abs=TOL)
    # the CAV stands at least until its own start wave
    assert plan.cav_release >= m.start[cav_id(0)] - TOL

    right = m.ems_right()
    t_right_end = plan.t_c if plan.lane_change else t_ev
    # right lane: behind every vehicle ahead of it, not ahead of its own M3 path, and not in
    # the way of the vehicle behind it
    for v in m.ahead(0, d):
        assert min_gap(ems, m.paths[v], 0.0, t_right_end) >= -TOL, f"EMS passes {v} (right)"
    assert min_gap(ems, right, 0.0, t_right_end) >= -TOL
    behind_r = [v for v in m.lanes[0] if m.x0[v] > d]
    if behind_r:
        assert min_gap(m.paths[behind_r[0]], ems, 0.0, t_right_end) >= -TOL
    if plan.lane_change:
        # a legal change point: on its right-lane path, behind the CAV's leader, not behind
        # the CAV (which holds or has not reached it)
        assert float(at(ems, plan.t_c)) == pytest.approx(plan.x_c, abs=TOL)
        assert float(at(right, plan.t_c)) == pytest.approx(plan.x_c, abs=TOL)
        assert float(at(cav, plan.t_c)) >= plan.x_c - TOL
        for v in m.ahead(1, x_a):
            assert float(at(m.paths[v], plan.t_c)) <= plan.x_c + TOL, f"{v} behind the gap"
            assert min_gap(ems, m.paths[v], plan.t_c, t_ev) >= -TOL, f"EMS passes {v} (left)"
        # the CAV, and so the left lane behind it, stays behind the EMS vehicle
        assert min_gap(cav, ems, plan.t_c, t_ev) >= -TOL
        # given its decision, the oracle's EMS vehicle is as early as the model allows
        given = m.ems_given(plan.x_c, plan.t_c, right)
        assert t_ev == pytest.approx(first_time_at(given, plan.ends[-1]), abs=TOL)
    else:
        assert t_ev == pytest.approx(first_time_at(right, plan.ends[-1]), abs=TOL)
    # nobody passes their leader
    for lane in m.lanes.values():
        for lead, foll in zip(lane, lane[1:], strict=False):
            assert min_gap(m.paths[foll], m.paths[lead], 0.0, HORIZON) >= -TOL

    # a bound: no other legal change point (a slowed CAV, further downstream) is earlier
    t_stay = first_time_at(right, plan.ends[-1])
    assert t_ev <= t_stay + TOL
    x_c0 = min(x_a, d)
    for x_c in np.linspace(x_c0, plan.ends[-1] + 1.0, 12):
        t_c = first_time_at(right, x_c) if x_c < d else d / m.w
        if all(float(at(m.paths[v], t_c)) <= x_c + TOL for v in m.ahead(1, x_a)):
            alt = m.ems_given(float(x_c), t_c, right)
            assert t_ev <= first_time_at(alt, plan.ends[-1]) + TOL


def test_event_model_catches_an_oracle_that_passes(cfgs):
    """The check above can fail: the old oracle's EMS vehicle (x_L split, V through the
    crossing) runs into b in 1x1 (x_a = 55, d = 60, b 47.5 m before stop line 1)."""
    cfg = cfgs["paper_1x1"]
    plan = oracle_plan(cfg, 55.0, 60.0)
    m = EventModel(cfg, 55.0, 60.0, plan)
    x_L = 60.0 * (1 / 10 + 1 / 15) / (1 / 10 + 2 / 15 - 1 / 35)
    t_s = 6.0 + (60.0 - x_L) / 15
    c = JUNCTION_CROSSING_M
    old = line_from(t_s, x_L, 35.0)  # from x_L at t_s at V, what the old row assumed
    b = m.ahead(1, 55.0)[-1]
    assert m.x0[b] == pytest.approx(47.5)
    assert min_gap(old, m.paths[b], t_s, t_s + (x_L + c) / 35) < -1.0
