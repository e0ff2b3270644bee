# The reward-weight and PPO search for paper_1x1 (marl-ems tune --config train/tune/paper_1x1.yaml).
# Base: train/configs/paper_1x1.yaml (fixed 120 s episodes, reward.after_exit ems_only, fast reset).
# Each trial: one seed, up to 450k CAV-row steps, a held-out evaluation every 50k (the trial's
# best is kept, selected by the paper's criterion: EMS travel time within 1 % of the shockwave
# controller's, then CAV travel time). ASHA stops the worse two thirds at 200k steps (policies
# drive as humans for their first 150-350k steps; a 150k rung ranked noise on paper_1x2).
# The paper's 1x1 weights are (0.1, 0.9, 0, 1); with them every run here drove as a human.
# Tried first: the paper's 1x1 weights and its 1x2 weights, each with the PPO settings that
# learned on paper_1x2.
name: paper_1x1
train_config: train/configs/paper_1x1.yaml
space:
  reward.nu1: {choice: [0.1, 0.3, 0.6, 1.0, 1.5]}  # EMS speed, CAV ahead in the other lane
  reward.nu2: {choice: [0.3, 0.6, 0.9]}            # CAV speed, same case
  reward.nu3: {choice: [0.0, 0.5, 1.0]}            # EMS speed once it is ahead of the CAV
  ppo.gamma: {choice: [0.99, 0.995]}
  ppo.gae_lambda: {choice: [0.95, 0.97]}
  ppo.n_epochs: {choice: [5, 10]}
  ppo.learning_rate: {loguniform: [0.0001, 0.001]}
  ppo.ent_coef: {choice: [0.0, 0.001, 0.005]}
  ppo.target_kl: {choice: [0.0, 0.02]}
num_samples: 16
search_seed: 0
ems_tolerance: 0.01
trial:
  total_steps: 450000
  eval_every: 50000
  workers: 2
  eval_workers: 2
points:
  paper_1x1_weights: {reward.nu1: 0.1, reward.nu2: 0.9, reward.nu3: 0.0, ppo.gamma: 0.99,
                      ppo.gae_lambda: 0.95, ppo.n_epochs: 5, ppo.learning_rate: 0.0003,
                      ppo.ent_coef: 0.0, ppo.target_kl: 0.0}
  paper_1x2_weights: {reward.nu1: 1.0, reward.nu2: 0.6, reward.nu3: 1.0, ppo.gamma: 0.99,
                      ppo.gae_lambda: 0.95, ppo.n_epochs: 5, ppo.learning_rate: 0.0003,
                      ppo.ent_coef: 0.0, ppo.target_kl: 0.0}
scheduler:
  type: asha
  grace_steps: 200000
  reduction_factor: 3
