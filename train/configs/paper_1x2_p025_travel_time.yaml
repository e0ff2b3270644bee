# Several CAVs (penetration 0.25, 24 slots) with the travel-time objective and a charge for
# the humans' time: each CAV pays w_ev per s the EMS vehicle is in the corridor, w_cav per s
# of its own time there and w_humans per human vehicle-second in the corridor, so that a CAV
# may help the EMS vehicle only where that costs the others little. Selected as the
# penetration study asks: EMS time below idle's with the humans' mean no higher than under
# shockwave (selection: penetration).
scenario: paper_1x2
scenario_overrides:
  start.x_a: [-195.0, 50.0]
  start.d: [8.5, 61.0]
  sim.end_on_clear: false
  sim.horizon: 240
  sim.fast_reset: true
  agents.placement: penetration
  agents.penetration: 0.25
  agents.num_cavs: 24
  agents.elapsed: true
  reward.kind: travel_time
  reward.w_ev: 10.0
  reward.w_cav: 1.0
  reward.w_humans: 0.1       # ~40 humans in the corridor: about 4 per s, like 0.4 EMS s
total_steps: 4000000         # CAV-row steps: 24 rows per env step
workers: 2
seed: 0
torch_threads: 1
checkpoint_every: 500000
keep_checkpoints: 2
eval_every: 400000
eval_seeds: 3
eval_workers: 2
selection: penetration
ppo:
  n_steps: 256               # per row per rollout: 2 workers x 24 rows x 256 = 12288 samples
  batch_size: 512
  n_epochs: 5
  learning_rate: 0.0003
  gamma: 0.999
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  log_std_init: 0.0
  net_arch: [32, 32, 32]
  normalize_reward: true
  mask_inactive: true        # empty slots' samples carry no decision
