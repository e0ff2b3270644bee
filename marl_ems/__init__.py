"""marl-ems: CAVs learning to clear a corridor for an emergency vehicle, in real SUMO."""

from marl_ems.config import ConfigError, ScenarioConfig, load_scenario
from marl_ems.versions import SUMO_VERSION

__all__ = ["SUMO_VERSION", "ConfigError", "ScenarioConfig", "load_scenario"]
__version__ = "0.1.0"
