"""The analytic oracle (paper Sec. VII-C): travel times that the appendix's shockwave model
allows, no simulation. It yields metric rows, not actions.

Equation numbers are the ones the appendix itself uses (Eq. 3a-3f for the Jordan formulas, 4 and
5 for T_cav, 6 and 7 for the CAV's speed bound, 8 for the two-intersection special case); a
sequential compile of the paper's tex numbers the same equations (11a)-(16).

The model (the appendix's assumptions, made explicit)
------------------------------------------------------
x is measured upstream of stop line 1 (stop line 2 is at x = -z, z = ``cfg.stop_line_gap``).
The standing vehicles are those ``plan_start`` places: every queue slot of both lanes (s = 7.5 m
apart; 12 per lane before stop line 1, in 1x2 4 before stop line 2), the EMS vehicle in the
right lane at d, the CAV in the left lane at x_a (a lane whose vehicle is asked off a slot is
shifted back so that it stands exactly there). Both corridor signals turn green at t0
(offset_2 = 0); the model holds while every arrival at a stop line is within that green (the
oracle raises otherwise).

* M1 start wave: a vehicle standing l from its stop line starts at l / w (Eq. 3a, 3b, 7).
* M2 speeds change instantaneously; free speed U, V for the EMS vehicle.
* M3 platoon: a vehicle that has a vehicle ahead of it in its own standing queue keeps its place
  in the discharging platoon and moves at U (the paper: "The EMS vehicle will move at the same
  speed as other vehicles in the queue (i.e., U)", Eq. 3c). A vehicle with nobody ahead in its
  queue, or one that has changed lanes, drives at its free speed until it reaches the vehicle
  ahead, then at that vehicle's speed: it never passes it (Eq. 3d = 3e is the EMS vehicle
  reaching the vehicle ahead of the split exactly at the stop line).
* M4 one lane change, right to left, into the gap the CAV opens: behind the CAV's leader and
  ahead of the CAV, which holds (v = 0) or has been slowed so that it has not yet reached the
  change point. No other gaps exist: the discharging left lane is closed beside the EMS vehicle
  (the paper's premise).
* Vehicles entering behind the queues (corridor inflow) are behind both and play no part.

A queue-1 vehicle standing at l reaches the point y past stop line 1 (x = -y) at
A(l, y) = l/w + (l + y)/U; a queue-2 vehicle standing l before stop line 2 at
l/w + (l + y - z)/U. Under M3 the vehicles ahead of one in the same lane all drive such
schedules: parallel lines that a follower at V meets at most once. The times reported are to
the end of intersection k (entering the next road): y_1 = c, y_2 = z + c, c = 20.8 m
(``JUNCTION_CROSSING_M``); E below is the last of them (c in 1x1, z + c in 1x2).

What the model implies (b: the CAV's leader, s before it; A_b = the latest arrival at E of the
left-lane vehicles ahead of the CAV, b's for a queue-1 b):

* x_a >= 0 and x_a <= d (the CAV is level with or ahead of the EMS vehicle), EMS vehicle with a
  vehicle ahead in its queue: the CAV holds at x_a until the EMS vehicle, moving at U in its
  platoon, reaches it at t_c = d/w + (d - x_a)/U (Eq. 3c with x_a for x_L); the EMS vehicle
  changes there and drives at V behind b:
      T_ev  = max(t_c + (x_a + E)/V, A_b),     A_b = (x_a - s)/w + (x_a - s + E)/U
      T_cav = t_c + (x_a + E)/U = d/w + (d + E)/U
  At stop line 1 without the max this is the paper's EMS time for x_a <= x_L, and T_cav is Eq. 4
  with the second term (d - x_a)/U: Eq. 4 as printed has (d - x_a)/w, but the CAV waits for
  the EMS vehicle to drive d - x_a at U (Eq. 3c), not for a wave.
  The same holds for x_a > x_L, where the paper slows the CAV and changes at x_L instead: with one
  CAV the vehicle ahead of the gap is b whatever the change point x_c <= x_a, the EMS time
  max(d/w + (d - x_c)/U + (x_c + E)/V, A_b) falls with x_c, so the hold at x_a is the earliest,
  and a CAV that lets the EMS vehicle in at any x_c ends behind it at
  d/w + (d - x_c)/U + (x_c + E)/U = d/w + (d + E)/U. Eq. 5 (x_a/w + x_a/U) is the unslowed
  CAV, which would reach x_L before the EMS vehicle (Eq. 6 fails) and leave no gap ahead of it.
  b binds (T_ev = A_b) in 1x1 at least where x_a >= x_L + s (b stands behind x_L, so by Eq.
  3d-3f it reaches the stop line after the EMS vehicle would) and through the crossing in some
  more; in 1x2 it binds over the link in most settings with a b before stop line 1 (the platoon
  ahead of the gap moves at U).
* x_a > d (the CAV is behind the EMS vehicle): the gap ahead of the CAV holds the EMS vehicle
  only if no left-lane vehicle stands between them; then it changes at its start (d at d/w) and
  drives at V behind b, and the CAV is not held. With both lanes on the slots b stands at
  x_a - s >= d, behind the EMS vehicle for good, so no gap helps and nobody waits:
      T_ev  = d/w + (d + E)/U,     T_cav = x_a/w + (x_a + E)/U  (Eq. 5, then E/U)
* x_a < 0 (1x2, the CAV in the queue before stop line 2, s_a = z + x_a from it): the EMS vehicle
  stays in its platoon at U past stop line 1 (the right lane ahead of it discharges at U, so
  Eq. 8's premise, the EMS vehicle at V after stop line 1, does not hold); the CAV holds until
  it arrives, t_c = d/w + (d - x_a)/U:
      T_ev  = max(t_c + (s_a + c)/V, A_b),     A_b = (s_a - s)/w + (s_a - s + c)/U
      T_cav = t_c + (s_a + c)/U = d/w + (d + z + c)/U
  Holding is earlier for the EMS vehicle in every such setting (t_c + (s_a + c)/V < the
  platoon's d/w + (d + z + c)/U), so the oracle holds even where Eq. 8 lets the paper's
  controller drive on; the queue-1 left-lane vehicles that reach the CAV first wait behind it.
* d the first slot (nobody ahead of the EMS vehicle in its queue): it drives at V from d/w,
  behind only the right lane of queue 2 (1x2), and changes lanes only where that is earlier.

The oracle computes these from the vehicles' schedules (``drive_behind``) rather than the closed
forms, so each case is one code path; tests/test_shockwave_oracle.py checks the closed forms by
hand and tests/test_oracle_property.py checks the returned paths against an event model of every
vehicle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from marl_ems.config import JUNCTION_CROSSING_M, ConfigError, ScenarioConfig

Path = tuple[tuple[float, float], ...]  # (t s, x m) breakpoints; linear between them

_EPS = 1e-9


@dataclass(frozen=True)
class Mover:
    """A vehicle on its own schedule: stands at x until t, then drives at speed."""

    x: float  # m
    t: float  # s
    speed: float  # m/s

    def at(self, t: float) -> float:
        return self.x - self.speed * max(0.0, t - self.t)


def time_at(path: Path, x: float) -> float:
    """When the path passes x: the last time it is there (a vehicle standing at x leaves it at
    the end of its stand). x must lie within the path."""
    found = [path[0][0]] if abs(path[0][1] - x) <= _EPS else []
    for (t0, x0), (t1, x1) in zip(path, path[1:], strict=False):
        if abs(x0 - x) <= _EPS and abs(x1 - x) <= _EPS:
            found.append(t1)  # standing at x
        elif x0 > x1 and x1 - _EPS <= x <= x0 + _EPS:
            found.append(t0 + (t1 - t0) * min(1.0, max(0.0, (x0 - x) / (x0 - x1))))
    if not found:
        raise ValueError(f"path {path} does not reach x = {x}")
    return max(found)


def drive_behind(
    t0: float, x0: float, speed: float, leaders: Sequence[Mover], x_end: float
) -> list[tuple[float, float]]:
    """The path from (t0, x0) to x_end at ``speed``, behind ``leaders`` (all ahead of x0 at t0):
    it rides behind the first it reaches (standing, if it reaches it before it starts), never
    past it. Each leader is on its own schedule, so it is met at most once (M3)."""
    best: tuple[float, float, Mover] | None = None  # (t, x) where a leader is reached
    for lead in leaders:
        if lead.at(t0) > x0 + _EPS:
            raise ValueError(f"leader {lead} is behind x = {x0} at t = {t0}")
        t_reach = t0 + (x0 - lead.x) / speed  # the follower at the leader's standing place
        if t_reach < lead.t:
            meet = (t_reach, lead.x)
        elif speed > lead.speed:
            t = (x0 - lead.x + speed * t0 - lead.speed * lead.t) / (speed - lead.speed)
            meet = (t, x0 - speed * (t - t0))
        else:
            continue  # never reached
        if meet[1] > x_end + _EPS and (best is None or meet[0] < best[0]):
            best = (meet[0], meet[1], lead)
    if best is None:
        return [(t0, x0), (t0 + (x0 - x_end) / speed, x_end)]
    t_m, x_m, lead = best
    path = [(t0, x0), (t_m, x_m)]
    if t_m < lead.t:  # waits behind a standing leader
        path.append((lead.t, lead.x))
    path.append((lead.t + (lead.x - x_end) / lead.speed, x_end))
    return _dedupe(path)


def _dedupe(path: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out = [path[0]]
    for p in path[1:]:
        if abs(p[0] - out[-1][0]) > _EPS or abs(p[1] - out[-1][1]) > _EPS:
            out.append(p)
    return out


@dataclass(frozen=True)
class OraclePlan:
    """The oracle's decisions and the paths they give the EMS vehicle and the CAV."""

    lane_change: bool  # the EMS vehicle changes into the gap ahead of the CAV
    x_c: float  # m, where (nan: no change)
    t_c: float  # s, when (nan: no change)
    cav_release: float  # s: the CAV stands at x_a until then (its own l / w without a change)
    ems_path: Path
    cav_path: Path
    ends: tuple[float, ...]  # x of the end of each intersection (entering the next road)


@dataclass(frozen=True)
class ModelStart:
    """The start state in the model's terms: who stands where (``plan_start``'s vehicles)."""

    d: float  # m, the EMS vehicle (right lane)
    x_a: float  # m, the CAV (left lane)
    right: tuple[Mover, ...]  # the right lane's other vehicles on their schedules, front first
    left: tuple[Mover, ...]  # the left lane's other vehicles


def model_start(cfg: ScenarioConfig, x_a: float, d: float) -> ModelStart:
    """The vehicles ``plan_start`` places for (x_a, d), each non-EMS one on its M1/M3 schedule:
    standing until l / w, then U (queue 2's l is measured to stop line 2)."""
    from marl_ems.start_state import EMS_ID, cav_id, plan_start

    sw, z = cfg.shockwave, cfg.stop_line_gap
    plan = plan_start(cfg, x_a, d)
    by_id = {s.veh_id: s for s in plan.spawns}
    cav = by_id.get(cav_id(0))
    if cav is None or cav.lane != 1:
        raise ConfigError("the oracle models one CAV, cav_0, in the left lane (lane 1)")
    lanes: dict[int, list[Mover]] = {0: [], 1: []}
    for s in plan.spawns:
        if s.veh_id in (EMS_ID, cav.veh_id):
            continue
        l = s.x + z if s.route == "corridor_from2" else s.x  # noqa: E741
        lanes.setdefault(s.lane, []).append(Mover(s.x, l / sw.w, sw.U))
    return ModelStart(
        d=by_id[EMS_ID].x,
        x_a=cav.x,
        right=tuple(sorted(lanes[0], key=lambda m: m.x)),
        left=tuple(sorted(lanes[1], key=lambda m: m.x)),
    )


def stop_line_distance(cfg: ScenarioConfig, x: float) -> float:
    """l: how far a standing vehicle at x is from the stop line it waits at."""
    return x if x >= 0 else x + cfg.stop_line_gap


def oracle_plan(cfg: ScenarioConfig, x_a: float, d: float) -> OraclePlan:
    """The earliest EMS time the model allows and the CAV time consistent with it."""
    sw = cfg.shockwave
    U, V, w = sw.U, sw.V, sw.w
    if cfg.network.intersections >= 2 and cfg.signals.offset_2 != 0:
        raise ConfigError(
            "the oracle assumes both corridor signals turn green at t0; "
            f"signals.offset_2 = {cfg.signals.offset_2:g}"
        )
    c, z = JUNCTION_CROSSING_M, cfg.stop_line_gap
    ends = (-c,) if cfg.network.intersections == 1 else (-c, -(z + c))
    x_end = ends[-1]
    st = model_start(cfg, x_a, d)
    d, x_a = st.d, st.x_a
    right = [m for m in st.right if m.x < d]
    left = [m for m in st.left if m.x < x_a]
    # M3: in its platoon at U when someone stands ahead of it in its own queue, else free at V
    in_platoon = any(m.x >= 0 for m in right)
    ems_stay = _dedupe([(0.0, d), *drive_behind(d / w, d, U if in_platoon else V, right, x_end)])
    best = (ems_stay[-1][0], False, ems_stay, math.nan, math.nan)
    # M4: the gap ahead of the CAV. Level with or ahead of the EMS vehicle, the CAV holds at x_a
    # until the EMS vehicle gets there; behind it, the EMS vehicle can only change at its start,
    # if no left-lane vehicle stands between them.
    x_c = min(x_a, d)
    t_c = time_at(tuple(ems_stay), x_c)
    if all(m.at(t_c) <= x_c + _EPS for m in left):
        prefix = [p for p in ems_stay if p[0] < t_c - _EPS]
        path = _dedupe([*prefix, *drive_behind(t_c, x_c, V, left, x_end)])
        if path[-1][0] < best[0] - _EPS:
            best = (path[-1][0], True, path, x_c, t_c)
    _, change, ems_path, x_c, t_c = best
    own_start = stop_line_distance(cfg, x_a) / w
    release = max(t_c, own_start) if change else own_start
    cav_path = _dedupe([(0.0, x_a), *drive_behind(release, x_a, U, left, x_end)])
    plan = OraclePlan(
        lane_change=change,
        x_c=x_c,
        t_c=t_c,
        cav_release=release,
        ems_path=tuple(ems_path),
        cav_path=tuple(cav_path),
        ends=ends,
    )
    _check_green(cfg, plan)
    return plan


def _check_green(cfg: ScenarioConfig, plan: OraclePlan) -> None:
    """The model has no red: every stop line the EMS vehicle or the CAV crosses must be crossed
    within the green that starts at t0."""
    green = cfg.signals.green
    stops = [0.0, -cfg.stop_line_gap][: cfg.network.intersections]
    for who, path in (("EMS vehicle", plan.ems_path), ("CAV", plan.cav_path)):
        for x in stops:
            if x < path[0][1] and (t := time_at(path, x)) > green + _EPS:
                raise ConfigError(
                    f"oracle: the {who} reaches the stop line at x = {x:g} m at {t:.1f} s, "
                    f"after the {green:g} s green; the model (no red) does not hold"
                )


def oracle_times(cfg: ScenarioConfig, x_a: float, d: float) -> dict[str, float]:
    """The metric row of the oracle for the setting (x_a, d) (m, as placed)."""
    plan = oracle_plan(cfg, x_a, d)
    x_a = plan.cav_path[0][1]
    row: dict[str, float] = {}
    for k, x_end in enumerate(plan.ends, start=1):
        row[f"T_ev_{k}"] = time_at(plan.ems_path, x_end)
        # a CAV that starts past intersection k has no time there
        row[f"T_cav_{k}"] = time_at(plan.cav_path, x_end) if x_a > x_end else math.nan
    n = len(plan.ends)
    row["T_ev"] = row[f"T_ev_{n}"]
    row["T_cav"] = row[f"T_cav_{n}"]
    row["ems_passed"] = row["cav_passed"] = True
    row["T_ev_c"], row["T_cav_c"] = row["T_ev"], row["T_cav"]
    return row
