# PPO for the paper's two-intersection scenario (marl-ems train --scenario paper_1x2).
scenario: paper_1x2
scenario_overrides:
  start.x_a: [-195.0, 50.0]  # m: every left-lane queue slot of both queues, one per episode
  start.d: [8.5, 61.0]       # m: right-lane slots 1..8
  # Fixed 120 s episodes (the evaluation window), as Flow ran them. Ending an episode once the
  # EMS vehicle and the CAV have passed rewards dawdling: the paper's reward pays the EMS
  # vehicle's speed every step while it is still in the network, so a CAV that delays its own
  # passing keeps the episode, and that income, going (seen: T_cav 55-63 s in training).
  sim.end_on_clear: false
  sim.horizon: 240
  # Reset by reloading SUMO's saved empty state (~3 ms instead of 8-9 ms, marl-ems bench; SUMO's
  # random streams run on across a worker's episodes, the run stays deterministic).
  sim.fast_reset: true
  # With fixed episodes a CAV that leaves the network would earn 0 from then on while one that
  # waits keeps earning nu * v_ev: the paper's reward pays it for waiting (seen: it held at
  # intersection 2 for 60-75 s where the shockwave controller drives on). So after exit the EMS
  # term nu1 * v_ev goes on ("free_flow", paying the speed limit too, taught it to ignore the
  # EMS vehicle: T_ev 35.4 s vs 26.7 s on the held-out settings).
  reward.after_exit: ems_only
  # The reward weights and PPO settings below are trial bdf2b_00008 of marl-ems tune --config
  # train/tune/paper_1x2.yaml (20 trials), ranked first on the held-out settings (marl-ems tune
  # --rerank; train/search/paper_1x2/reranked.csv). The paper's weights are (1, 0.6, 1, 1): a
  # lower nu2 makes the CAV's own speed count less while it holds for the EMS vehicle.
  reward.nu1: 1.0
  reward.nu2: 0.3
  reward.nu3: 0.5
total_steps: 600000          # CAV-row steps (one row per CAV slot per env step)
workers: 2                   # processes, one SUMO each (2 cores)
seed: 0
torch_threads: 1             # one torch thread is as fast as two here
checkpoint_every: 50000
keep_checkpoints: 2
eval_every: 50000            # held-out settings (scenario evaluation.held_out) vs shockwave
selection_ems_tolerance: 0.01  # best/: EMS within 1 % of shockwave, then CAV time (the paper's)
eval_seeds: 3
eval_workers: 2
ppo:
  n_steps: 1024              # per worker per rollout: 2048 samples a rollout with 2 workers
  batch_size: 512
  n_epochs: 10               # Flow/RLlib's default 10 SGD iterations (the search's pick)
  # The paper's 1e-3 and 0.999 are the defaults of PPOConfig. Tried here on 1x2 (900k steps
  # each, marl-ems model cards on the default grid): with 0.999 the CAV waits for the EMS
  # vehicle far too long (the undiscounted sum of v_cav is just distance, so waiting is almost
  # free); 0.99 makes its own speed count. The search kept 0.99 (0.995 in 6 of 20 trials).
  learning_rate: 0.0008590995982786519  # the search's pick (log-uniform in [1e-4, 1e-3])
  gamma: 0.99
  gae_lambda: 0.97           # Flow/RLlib's default (the search's pick)
  clip_range: 0.2
  ent_coef: 0.001            # the search's pick
  target_kl: 0.0             # SB3's KL limit off: with 0.02 none of 7 trials learned to hold
  vf_coef: 0.5
  max_grad_norm: 0.5
  log_std_init: 0.0
  net_arch: [32, 32, 32]     # paper: MLP 3 x 32
  normalize_reward: true
