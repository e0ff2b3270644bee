"""The environment: the PettingZoo ``ParallelEnv`` whose agents are the CAVs and, optionally,
the signals (``corridor``; its docstring is the MDP spec), and the single-CAV Gymnasium view
of it (``gym``). Users import both through ``marl_ems.ems_corridor_v0``."""
