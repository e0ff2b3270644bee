"""ems_corridor_v0: the environment under its PettingZoo name (``parallel_env``, ``env`` for
the AEC version, ``EmsCorridorEnv``) and its single-CAV Gymnasium view (``gym_env``).

The env itself lives in ``marl_ems.env.corridor``, whose docstring is the MDP spec (at import
this module's ``__doc__`` becomes it, so ``help(ems_corridor_v0)`` shows the spec), and the
Gymnasium view in ``marl_ems.env.gym``; this module is what users import.
"""

from marl_ems.env import corridor as _corridor
from marl_ems.env.corridor import ActionError, EmsCorridorEnv, env, parallel_env
from marl_ems.env.gym import EmsCorridorGymEnv, gym_env

__doc__ = _corridor.__doc__
__all__ = ["ActionError", "EmsCorridorEnv", "EmsCorridorGymEnv", "env", "gym_env", "parallel_env"]
