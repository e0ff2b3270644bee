# paper_1x1_travel_time.yaml with the hold/go action (agents.action hold_go, not the paper's;
# a labelled option): each step the CAV either brakes at agents.max_accel (hold) or is given to
# SUMO's IDM (go), exactly the hold:T family's actions, so the policy only learns when to stop
# holding (per setting, from p_ev, p_cav and t_elapsed); it starts holding 88 % of the steps
# (ppo.init_hold_logit 2, the counterpart of init_action_mean -1). The reward, observation,
# selection and PPO settings are the travel-time config's.
# Measured, seeds 0-4: 1 of 5 meets the bar on the default grid and the test set (seed 3),
# against 2 of 5 with the continuous action (train/policies/paper_1x1_travel_time.notes.md).
scenario: paper_1x1
scenario_overrides:
  start.x_a: [1.0, 61.0]     # m: left-lane queue slots 0..8, one per episode
  start.d: [8.5, 61.0]       # m: right-lane slots 1..8
  sim.end_on_clear: false    # fixed 120 s episodes (the evaluation window)
  sim.horizon: 240
  sim.fast_reset: true
  reward.kind: travel_time
  # EMS seconds count 30 times a CAV second. The audit puts the optimum where the claim is
  # for any w_ev >= 10 (train/audit/paper_1x1_travel_time: 10: CAV -33 %, 30: -27 %); at 10
  # the mean over settings of every uniform hold is below idle's, so PPO drifted to idle
  # (seed 1 in 100k steps); at 30 it settled (runs in train/policies/paper_1x1_travel_time.notes.md).
  reward.w_ev: 30.0
  reward.w_cav: 1.0
  agents.elapsed: true
  agents.action: hold_go     # 1 hold (brake), 0 go (IDM)
total_steps: 600000          # CAV-row steps
workers: 2
seed: 0
torch_threads: 1
checkpoint_every: 50000
keep_checkpoints: 2
eval_every: 25000            # held-out settings (scenario evaluation.held_out) vs shockwave
selection_ems_tolerance: 0.01  # best/: EMS within 1 % of shockwave, then CAV time (the paper's)
selection_strict: true       # lexicographic: any evaluation within the EMS tolerance ranks first
eval_seeds: 3
eval_workers: 2
ppo:
  n_steps: 1024
  batch_size: 512
  n_epochs: 10
  learning_rate: 0.0003
  gamma: 0.999               # the paper's: the return is then (almost) the travel times
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  log_std_init: 0.0
  init_hold_logit: 2.0       # start holding (P(hold) 0.88)
  net_arch: [32, 32, 32]     # paper: MLP 3 x 32
  normalize_reward: true
