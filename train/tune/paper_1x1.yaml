# The reward-weight and PPO search for paper_1x1 (marl-ems tune --config train/tune/paper_1x1.yaml).
# Base: train/configs/paper_1x1.yaml (fixed 120 s episodes, reward.after_exit ems_only, fast reset).
# Each trial: one seed, up to 450k CAV-row steps, a held-out evaluation every 50k (the trial's
# best is kept, selected by the paper's criterion: EMS travel time within 1 % of the shockwave
# controller's, then CAV travel time). ASHA stops trials behind at 100k and 300k steps.
# The paper's 1x1 weights are (0.1, 0.9, 0, 1); with them every run here drove as a human.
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
num_samples: 24
search_seed: 0
ems_tolerance: 0.01
trial:
  total_steps: 450000
  eval_every: 50000
  workers: 2
  eval_workers: 2
scheduler:
  type: asha
  grace_steps: 100000
  reduction_factor: 3
