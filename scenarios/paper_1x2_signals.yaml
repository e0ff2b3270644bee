# The paper's two-intersection setup (Suo, Jayawardana, Wu, IEEE T-ITS): a 1x2 grid, one CAV.
# paper_1x2_signals: the same grid and start states with cross-street traffic, and the signals
# as agents (issue 15). Only the signals and cross_inflow sections differ from paper_1x2.yaml.
name: paper_1x2_signals
description: "paper_1x2 with cross-street traffic; two signals as agents tls_* next to the CAV"
network:
  intersections: 2        # corridor signals in a row (1x2 grid)
  lanes: 2                # lanes per approach
  approach_length: 175.0  # m, lane length from the upstream junction to the stop line
  speed_limit: 15.0       # m/s, non-EMS vehicles
signals:
  green: 31.0             # s, each direction
  yellow: 6.0             # s, then red (a direction is red for green + yellow = 37 s)
  offset_2: 0.0           # s, corridor green at intersection 2 starts this long after t0
  agents: true            # signals are agents tls_0 .. (Discrete(2): keep, advance to the next phase)
  decision_interval: 1.0  # s between a signal's decisions (2 steps); its action is not read between them
  min_green: 7.0          # s: an earlier advance is refused and counted (the env's safety rule)
  max_green: 60.0         # s: the env ends a green this long (room for a preemption's green extension)
  all_red: 0.0            # s after each yellow (0: none, as in the paper's plan)
  v2i_range: 300.0        # m: a signal sees the EMS vehicle this far upstream of its stop line (as v2v_range)
  reward_ems_speed: 1.0   # signal reward: + this x v_ev (m/s) while the EMS vehicle approaches within range,
  reward_queue: 0.1       # - this x halting vehicles on the signal's approaches,
  reward_queue_term: queue
  reward_cross_delay: 0.1 # - this x the cross street's delay rate (veh)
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
  cross_inflow: 1000.0    # veh/h per cross-street direction, both lanes together. Why 1000: the
                          # cross street's critical lane flow (500 veh/h/lane) then equals the
                          # corridor's (1000 veh/h on 2 lanes), so the paper's equal 31/31 split
                          # is the balanced plan and every second of green a signal gives the
                          # corridor is taken from an equally loaded street (with 0, as in the
                          # paper, favouring the corridor costs nothing). Undersaturated: under
                          # the plan at most 6 vehicles halt per cross lane (a lane holds 23), so
                          # queues clear every cycle and a preemption's cost shows up as delay,
                          # not gridlock. Measured (1x2, 2 seeds x d 16/38.5/61, 120 s, SUMO 1.28;
                          # cross-street stopped delay, both signals): fixed plan 1,392 veh s,
                          # T_ev 80 s at d 61 (it misses green at signal 2); preempt 1,423 veh s,
                          # T_ev 37 s there; max_pressure 697 veh s, T_ev 37-89 s.
  queue_slots: 12         # standing vehicles per lane before intersection 1 at t0 (7.5 m apart)
  downstream_queue_slots: 4  # standing vehicles per lane before intersection 2 at t0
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
reward:                   # paper Table II (two intersections)
  nu1: 1.0
  nu2: 0.6
  nu3: 1.0
  nu4: 1.0
start:                    # the (x_a, d) setting at t0, m from stop line 1; a [low, high] pair samples
  x_a: 40.0               # CAV, left lane; negative: downstream, in the queue of intersection 2
  d: 60.0                 # EMS vehicle, right lane
shockwave:                # the model-based controller and the oracle (paper appendix)
  U: 15.0                 # m/s, speed of discharging traffic
  V: 35.0                 # m/s, EMS speed after its lane change
  w: 10.0                 # m/s, queue-discharge (start) wave; tuned in the paper, a knob here
  speed_margin: 0.9       # x_a > x_L: the CAV drives at this fraction of the largest speed
                          # that keeps it from reaching x_L before the EMS vehicle
evaluation:
  # Default sweep grid [x_a, d] (m), placed exactly (each lane's queue is shifted around the
  # request). The paper's three regions of its 1x2 heatmaps: green, both vehicles stopped at
  # intersection 1 (x_a >= 0; the shockwave CAV holds if x_a <= x_L = 0.81 d, else slows);
  # yellow, the CAV at intersection 2 and the EMS vehicle at intersection 1 where Eq. 8 fails
  # (s = z - |x_a| to stop line 2, z = 195.8 m: s/w + s/U > d/w + d/V; the shockwave CAV holds);
  # purple, the paper's failure case, Eq. 8 holds and the model-based CAV drives on. Every green
  # and yellow setting tells idle and shockwave apart (paired T_ev or T_cav difference beyond its
  # 95 % interval over 5 seeds, SUMO 1.28); in purple the shockwave CAV drives as idle by design:
  # there the paper's learned CAV waited, so these test that a policy learns to drive on.
  # d <= 38.5: from d = 46 on, the EMS vehicle reaches stop line 2 at the end of its green and
  # misses it in some seeds, not others (T_ev about 30 s or 78 s; at d = 46 in 1 of 5 seeds at
  # x_a = 16 and at 38.5, spreads of 43-46 s over 3 seeds at d = 53.5 and 61), which swamps
  # the comparison.
  grid:
    - [1, 8.5]         # green, hold (x_L 6.9)
    - [1, 16]          # green, hold (x_L 13.0); the paper's Fig. 11
    - [8.5, 16]        # green, hold
    - [1, 23.5]        # green, hold (x_L 19.1)
    - [16, 23.5]       # green, hold
    - [1, 31]          # green, hold (x_L 25.2)
    - [23.5, 31]       # green, hold, just before x_L
    - [27, 31]         # green, slow (x_L < x_a < d)
    - [1, 38.5]        # green, hold (x_L 31.3)
    - [16, 38.5]       # green, hold
    - [31, 38.5]       # green, hold, just before x_L
    - [-194.8, 1]      # yellow, s 1: Eq. 8 0.17 s > 0.13 s (the EMS vehicle first in its queue)
    - [-179.8, 1]      # yellow, s 16: 2.67 s > 0.13 s
    - [-187.3, 8.5]    # yellow, s 8.5: 1.42 s > 1.09 s (where -191 used to snap to)
    - [-179.8, 8.5]    # yellow, s 16: 2.67 s > 1.09 s
    - [-172.3, 8.5]    # yellow, s 23.5: 3.92 s > 1.09 s
    - [-172.3, 16]     # yellow, s 23.5: 3.92 s > 2.06 s
    - [-172.3, 23.5]   # yellow, s 23.5: 3.92 s > 3.02 s
    - [-191, 8.5]      # purple, s 4.8: 0.80 s <= 1.09 s; the paper's Fig. 12 (idle = shockwave)
    - [-179.8, 23.5]   # purple, s 16: 2.67 s <= 3.02 s, near the Eq. 8 border (idle = shockwave)
  # Selection (evaluation during training, marl-ems tune): settings outside the grid in the
  # grid's regions and about its proportions (5 green, 3 yellow, 2 purple), d <= 38.5 like the
  # grid. The earlier six (3 of them with d >= 38.5, where holding matters least) ranked a
  # policy that gave up 5.6 % of the EMS time on the grid above one that kept it.
  held_out:
    - [8.5, 23.5]      # green
    - [8.5, 31]        # green
    - [16, 31]         # green
    - [8.5, 38.5]      # green
    - [23.5, 38.5]     # green
    - [-179.8, 16]     # yellow, s 16 > 0.771 d: Eq. 8 fails
    - [-187.3, 1]      # yellow
    - [-172.3, 1]      # yellow
    - [-194.8, 23.5]   # purple, s 1 <= 0.771 d: Eq. 8 holds
    - [-187.3, 16]     # purple
  # Test (--grid test; the signal study's "test" part): settings and seeds no selection saw,
  # neither training's (held_out and the late arrivals of train/configs/paper_1x2_signals.yaml's
  # eval_grid) nor a search's: off the queue slots (placed exactly), in the paper's regime
  # (5 green, 3 yellow, 2 purple) and four late arrivals (d 55-58 m).
  test:
    - [4, 12]          # green
    - [5, 20]          # green
    - [12, 27]         # green
    - [20, 35]         # green
    - [30, 36]         # green, slow
    - [-183.8, 4]      # yellow
    - [-175.8, 12]     # yellow
    - [-168.8, 20]     # yellow
    - [-192.8, 12]     # purple
    - [-185.8, 20]     # purple
    - [5, 58]          # late
    - [30, 57]         # late
    - [-175.8, 58]     # late
    - [12, 55]         # late
  episode_steps: 240      # 120 s: every controller is measured on the same window
  base_seed: 20240        # SUMO seeds of sweeps derive from this, the setting and the seed index
