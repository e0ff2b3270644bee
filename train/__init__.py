"""Training entry points: ``python -m train.ppo`` is ``marl-ems train``."""
