"""Training: shared-policy PPO per agent kind on two backends that stand side by side.

* ``config``: the training config (``TrainConfig``, its PPO and RLlib sections) and loaders;
* ``run``: what both backends share: ``RunState``, run.json, logs, the schedule, ``drive``;
* ``selection``: the held-out evaluation, its references and the scores that pick best/;
* ``sb3``: stable-baselines3 PPO on rollout workers (``rollout_workers``, ``worker_loop``,
  ``ppo_update``), the default backend;
* ``rllib``: RLlib PPO on Ray (``--backend rllib``);
* ``tune``: the search over training configs on Ray Tune;
* ``frozen``: kinds held fixed under a controller; ``warm_start``: a bundle that imitates a
  scripted controller.
"""
