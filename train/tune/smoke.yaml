# A two-trial search of a few thousand steps each: what CI runs (marl-ems tune --config
# train/tune/smoke.yaml). Too short to learn anything; it checks the machinery end to end.
name: smoke
train_config: train/configs/paper_1x2.yaml
space:
  reward.nu1: {grid: [0.5, 1.0]}
num_samples: 1
search_seed: 0
ems_tolerance: 0.01
trial:
  total_steps: 4096
  eval_every: 2048
  workers: 1
  eval_workers: 1
scheduler:              # ASHA with its only rung at the budget: Tune ends each trial there
  type: asha            # (sys.exit in tune.report), the path every ASHA-stopped trial takes
  grace_steps: 4096
