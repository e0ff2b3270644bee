# PPO on paper_1x2 with the paper's Eq. 7 at the weights marl-ems audit ranks first for it
# (marl-ems audit --config train/configs/paper_1x2.yaml --search-weights --gammas
# 0.99,0.995,0.999, train/audit/paper_1x2/weights_paper.csv: nu 0.25, 1, 0.5, 1 at gamma 0.99
# puts the reward's per-setting optimum at EMS +0.0 %, CAV -18.3 % vs shockwave on the default
# grid), with the recipe of paper_1x2_travel_time.yaml (t_elapsed, braking start, strict
# selection) so that the objectives differ in the reward alone. The paper's method with the
# audit's weights.
scenario: paper_1x2
scenario_overrides:
  start.x_a: [-195.0, 50.0]  # m: every left-lane queue slot of both queues
  start.d: [8.5, 61.0]       # m: right-lane slots 1..8
  sim.end_on_clear: false    # fixed 120 s episodes (the evaluation window)
  sim.horizon: 240
  sim.fast_reset: true
  reward.kind: paper
  reward.nu1: 0.25
  reward.nu2: 1.0
  reward.nu3: 0.5
  reward.nu4: 1.0
  reward.after_exit: ems_only  # as audited (train/configs/paper_1x2.yaml)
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
  gamma: 0.99                # the audit's gamma for these weights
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
