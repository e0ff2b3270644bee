# PPO on paper_1x1 with the travel-time objective (reward.kind travel_time) instead of Eq. 7:
# each step costs w_ev per s while the EMS vehicle is in the corridor and w_cav per s for the
# CAV, so an episode's return is -(w_ev T_ev + w_cav T_cav) (undiscounted). marl-ems audit
# --config train/configs/paper_1x1.yaml shows why Eq. 7 is not used here: its optimum on the
# hold:T family is idle's point. The observation adds t_elapsed (agents.elapsed, not the
# paper's): a hold-for-T policy needs the time since t0 to be Markov.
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
  # Start every CAV braking (the hold basin): from the SB3 default (keep the speed) PPO ends
  # at idle's point; from here it shortens the holds (not the paper's initialisation).
  init_action_mean: -1.0
  net_arch: [32, 32, 32]     # paper: MLP 3 x 32
  normalize_reward: true
