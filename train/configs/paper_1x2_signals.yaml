# A CAV policy and a signal policy trained together on paper_1x2_signals (issue 15):
#   marl-ems train --backend rllib --config train/configs/paper_1x2_signals.yaml --out runs/NAME
# or, with the project's rollout workers and one SB3 PPO update per kind, without --backend;
# hold one kind fixed with --set frozen.tls=preempt (or frozen.cav=idle).
# Everything but the scenario and the rllib section is train/configs/paper_1x2.yaml's (the
# searched CAV settings); the signals share its PPO settings.
scenario: paper_1x2_signals
scenario_overrides:
  start.x_a: [-195.0, 50.0]  # m: every left-lane queue slot of both queues, one per episode
  start.d: [8.5, 61.0]       # m: right-lane slots 1..8
  sim.end_on_clear: false    # fixed 120 s episodes, the evaluation window (see paper_1x2.yaml)
  sim.horizon: 240
  sim.fast_reset: true
  reward.after_exit: ems_only
  reward.nu1: 1.0
  reward.nu2: 0.3
  reward.nu3: 0.5
total_steps: 600000          # agent steps: the CAV's every step; a signal's every step (SB3 path) or decision steps (rllib)
workers: 2
seed: 0
torch_threads: 1
checkpoint_every: 50000
keep_checkpoints: 2
eval_every: 50000            # held-out settings: the pair (cav + tls) vs shockwave under the plan
selection: signals           # best/: EMS time, cross-street delay no worse than under preemption
selection_ems_tolerance: 0.01
eval_seeds: 3
# The held-out settings plus six where the EMS vehicle arrives after the green (d 53.5-61 m,
# the report's late grid): on the held-out ones alone preemption never fires and no signal can
# change the EMS time, so selection rewarded cross-street delay only (the policies shipped
# before were: see train/policies/paper_1x2_signals_*.notes.md).
eval_grid: "held_out;1,61;16,61;40,61;-179.8,61;1,53.5;40,53.5"
eval_workers: 2
ppo:
  n_steps: 1024
  batch_size: 512
  n_epochs: 10
  learning_rate: 0.0008590995982786519
  gamma: 0.99
  gae_lambda: 0.97
  clip_range: 0.2
  ent_coef: 0.001
  target_kl: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  log_std_init: 0.0
  net_arch: [32, 32, 32]
  normalize_reward: true
rllib:
  num_env_runners: 2         # one SUMO each (2 cores); the update runs in the driver
  policy_mapping: {"cav_": cav, "tls_": tls}
