# Five training seeds of the shipped paper_1x2 config (train/configs/paper_1x2.yaml, the trial
# of train/tune/paper_1x2.yaml ranked first on the held-out settings): marl-ems tune --config train/tune/paper_1x2_seeds.yaml.
# Each seed's best held-out policy is then evaluated on the default grid by
# marl-ems card --policy train/policies/paper_1x2 --seed-search train/search/paper_1x2_seeds.
name: paper_1x2_seeds
train_config: train/configs/paper_1x2.yaml
space:
  seed: {grid: [0, 1, 2, 3, 4]}
num_samples: 1
ems_tolerance: 0.01
trial:
  total_steps: 600000
  eval_every: 50000
  workers: 2
  eval_workers: 2
scheduler:
  type: none
