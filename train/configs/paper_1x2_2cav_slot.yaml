# The two-CAV setting of paper_1x2_2cav.yaml with a one-hot of the agent slot appended to the
# observation: the agent-indicator study of train/policies/paper_1x2_2cav.notes.md
# (marl-ems train --config train/configs/paper_1x2_2cav_slot.yaml --seed S).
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
  agents.num_cavs: 2
  # a one-hot of the agent slot appended to the observation (the agent-indicator study)
  agents.slot_indicator: true
total_steps: 1200000         # CAV-row steps: two rows per env step
workers: 2                   # processes, one SUMO each (2 cores)
seed: 0
torch_threads: 1             # one torch thread is as fast as two here
checkpoint_every: 50000
keep_checkpoints: 2
eval_every: 100000           # held-out settings (scenario evaluation.held_out) vs shockwave
eval_seeds: 3
eval_workers: 2
ppo:
  n_steps: 1024              # per worker per rollout: 2048 samples a rollout with 2 workers
  batch_size: 512
  n_epochs: 5
  # The paper's 1e-3 and 0.999 are the defaults of PPOConfig. Tried here on 1x2 (900k steps
  # each, marl-ems model cards on the default grid): with 0.999 the CAV waits for the EMS
  # vehicle far too long (the undiscounted sum of v_cav is just distance, so waiting is almost
  # free); 0.99 makes its own speed count. 3e-4 was steadier than 1e-3 (both peaked early).
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  log_std_init: 0.0
  net_arch: [32, 32, 32]     # paper: MLP 3 x 32
  normalize_reward: true
