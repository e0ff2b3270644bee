"""marl-ems: CAVs learning to clear a corridor for an emergency vehicle, in real SUMO."""

from marl_ems.config import ConfigError, ScenarioConfig, load_scenario
from marl_ems.versions import SUMO_VERSION


def _version() -> str:
    """The installed package's version; in a checkout that is not installed, pyproject's."""
    from importlib import metadata

    try:
        return metadata.version("marl-ems")
    except metadata.PackageNotFoundError:
        import re
        from pathlib import Path

        try:
            text = (Path(__file__).resolve().parent.parent / "pyproject.toml").read_text()
        except OSError:
            return "0+unknown"
        m = re.search(r'(?m)^version\s*=\s*"([^"]+)"', text)
        return m.group(1) if m else "0+unknown"


__version__ = _version()
__all__ = ["SUMO_VERSION", "ConfigError", "ScenarioConfig", "load_scenario"]
