# The reward and PPO search for the penetration config (marl-ems tune --config
# train/tune/paper_1x2_p025.yaml): every queued or arriving vehicle a CAV with p = 0.25, one
# policy shared by the 24 CAV slots. Selection (training's `selection: penetration`): the EMS
# vehicle's held-out travel time, with the humans' mean travel time above the shockwave
# controller's weighted heavily; a trial "beats" the baselines when its EMS time is below
# idle's and the humans' time no higher than under shockwave. Five hand-run attempts (docs/lab-notes/results.md,
# train/policies/paper_1x2_p025.notes.md) drove as humans.
name: paper_1x2_p025
train_config: train/configs/paper_1x2_p025.yaml
space:
  reward.nu1: {choice: [0.6, 1.0, 2.0]}        # EMS speed, CAV ahead in the other lane
  reward.nu2: {choice: [0.3, 0.6]}             # CAV speed, same case
  reward.ems_range: {choice: [100.0, 1000000.0]}  # EMS terms only within 100 m, or everywhere
  ppo.mask_inactive: {choice: [false, true]}   # empty slots out of the policy gradient
  ppo.gamma: {choice: [0.99, 0.995]}
  ppo.learning_rate: {loguniform: [0.0001, 0.001]}
  ppo.ent_coef: {choice: [0.0, 0.001]}
num_samples: 6
search_seed: 0
ems_tolerance: 0.01
selection: penetration
trial:
  total_steps: 1600000         # CAV-row steps: 24 rows per env step (67k env steps)
  eval_every: 400000
  workers: 2
  eval_workers: 2
scheduler:
  type: asha
  grace_steps: 800000
  reduction_factor: 3
