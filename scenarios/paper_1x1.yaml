# The paper's single-intersection setup (Suo, Jayawardana, Wu, IEEE T-ITS): a 1x1 grid, one CAV.
name: paper_1x1
description: "1x1 grid, one fixed-time signal, one CAV next to the EMS vehicle (paper, Sec. VI)"
network:
  intersections: 1        # one corridor signal (1x1 grid)
  lanes: 2                # lanes per approach
  approach_length: 175.0  # m, lane length from the upstream junction to the stop line
  speed_limit: 15.0       # m/s, non-EMS vehicles
signals:
  green: 31.0             # s, each direction
  yellow: 6.0             # s, then red (a direction is red for green + yellow = 37 s)
  offset_2: 0.0           # s, (1x2 only)
vehicles:
  car_follow_model: IDM   # humans (and an uncommanded CAV): SUMO's native IDM, as Flow used
  accel: 3.0              # m/s^2, every vehicle
  decel: 3.0              # m/s^2, every vehicle
  tau: 1.0                # s, desired time headway (Flow's default)
  length: 5.0             # m
  min_gap: 2.5            # m; jam spacing = length + min_gap = 7.5 m
  speed_dev: 0.1          # spread of humans' desired speed (what makes seeds differ)
  ems_speed: 35.0         # m/s, EMS desired speed
  ems_mode: plain         # plain: obeys signals (paper); bluelight: SUMO's bluelight device
  ems_lc_speed_gain: 10.0 # LC2013 lcSpeedGain of the EMS vehicle: with SUMO's default 1 it
                          # took the gap a holding CAV opens in 1 of 6 1x1 settings (SUMO
                          # 1.28), with 10 in 3 of 6. The command: docs/lab-notes/results.md.
demand:
  corridor_inflow: 1000.0 # veh/h entering the corridor, both lanes together
  cross_inflow: 0.0       # veh/h per cross-street direction (0 as in the authors' code)
  queue_slots: 12         # standing vehicles per lane before intersection 1 at t0 (7.5 m apart)
  downstream_queue_slots: 0  # no second intersection
sim:
  step_length: 0.5        # s
  horizon: 600            # steps (300 s)
  end_on_clear: true      # end once the EMS vehicle and the CAV have passed the last signal
agents:
  num_cavs: 1             # CAVs in the left lane (agents cav_0 ..)
  cav_spacing_slots: 3    # extra CAVs stand this many slots behind the previous one
  v2v_range: 300.0        # m, r: EMS data reach the CAV only within this distance
  sensor_range: 100.0     # m, leader/follower sensing
  max_accel: 3.0          # m/s^2, action 1.0 = this acceleration
reward:                   # paper Table I (single intersection)
  nu1: 0.1
  nu2: 0.9
  nu3: 0.0
  nu4: 1.0
start:                    # the (x_a, d) setting at t0, m from stop line 1; a [low, high] pair samples
  x_a: 40.0               # CAV, left lane (no negative x_a in 1x1)
  d: 60.0                 # EMS vehicle, right lane
shockwave:                # the model-based controller and the oracle (paper appendix)
  U: 15.0                 # m/s, speed of discharging traffic
  V: 35.0                 # m/s, EMS speed after its lane change
  w: 10.0                 # m/s, queue-discharge (start) wave; tuned in the paper, a knob here
  speed_margin: 0.9       # x_a > x_L: the CAV drives at this fraction of the largest speed
                          # that keeps it from reaching x_L before the EMS vehicle
evaluation:
  # Default sweep grid [x_a, d] (m), placed exactly. One intersection: only the paper's green
  # region (both vehicles stopped at intersection 1). The shockwave CAV holds if x_a <= x_L =
  # 0.81 d, else slows; every setting tells idle and shockwave apart (paired T_cav difference
  # 3-18 s, beyond its 95 % interval over 5 seeds, SUMO 1.28). Mostly x_a < d (the CAV ahead of
  # the EMS vehicle). Behind it (x_a > d) holding cannot help: the shockwave CAV slows a little
  # (T_cav +0.3-3 s) or, from about 15 m behind, drives as idle (identical rows). Two x_a = d
  # settings stay: the CAV beside the EMS vehicle, where the shockwave CAV slows for no EMS
  # gain (T_cav +3-4 s, T_ev equal): a learned CAV should drive on there.
  grid:
    - [1, 8.5]         # green, hold (x_L 6.9)
    - [1, 16]          # green, hold (x_L 13.0); the paper's Fig. 11
    - [8.5, 16]        # green, hold
    - [16, 16]         # green, x_a = d: slow (beside the EMS vehicle)
    - [1, 23.5]        # green, hold (x_L 19.1)
    - [16, 23.5]       # green, hold
    - [8.5, 31]        # green, hold (x_L 25.2)
    - [23.5, 31]       # green, hold, just before x_L
    - [31, 31]         # green, x_a = d: slow (beside the EMS vehicle)
    - [1, 38.5]        # green, hold (x_L 31.3)
    - [31, 38.5]       # green, hold, just before x_L
    - [8.5, 46]        # green, hold (x_L 37.4)
    - [31, 46]         # green, hold
    - [38.5, 46]       # green, slow (x_L < x_a < d)
    - [16, 53.5]       # green, hold (x_L 43.5)
    - [46, 53.5]       # green, slow
    - [1, 61]          # green, hold (x_L 49.7)
    - [38.5, 61]       # green, hold
    - [46, 61]         # green, hold, just before x_L
    - [53.5, 61]       # green, slow
  # Selection (evaluation during training, marl-ems tune): settings outside the grid over its
  # range of d (the earlier four reached d = 76, beyond the grid), one beside the EMS vehicle.
  held_out:
    - [8.5, 23.5]
    - [16, 31]
    - [23.5, 38.5]
    - [23.5, 46]
    - [8.5, 53.5]
    - [31, 61]
    - [23.5, 23.5]     # x_a = d, beside the EMS vehicle
  # Test (--grid test): settings no selection sees, off the queue slots (the start state places
  # them exactly), in the grid's regions: the CAV ahead of x_L (hold), between x_L and d (slow),
  # and beside the EMS vehicle. A shipped policy's independent numbers come from these with
  # fresh seeds.
  test:
    - [4, 12]          # green, hold (x_L 9.7)
    - [5, 20]          # green, hold (x_L 16.2)
    - [12, 27]         # green, hold (x_L 21.9)
    - [20, 35]         # green, hold (x_L 28.4)
    - [30, 36]         # green, slow (x_L 29.2 < x_a < d)
    - [10, 45]         # green, hold (x_L 36.5)
    - [25, 50]         # green, hold (x_L 40.6)
    - [50, 50]         # green, x_a = d: beside the EMS vehicle
  episode_steps: 240      # 120 s: every controller is measured on the same window
  base_seed: 20240        # SUMO seeds of sweeps derive from this, the setting and the seed index
