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

# ``marl_ems.evaluate`` is the sweep module and, called, the Python API's evaluate()
# (marl_ems.api.evaluate): ``from marl_ems import evaluate`` and ``import marl_ems.evaluate``
# both keep working.
from marl_ems import evaluate  # noqa: E402 - the sweep module, made callable below
from marl_ems.api import make_evaluate_callable as _make_evaluate_callable  # noqa: E402

_make_evaluate_callable(evaluate)

__all__ = ["SUMO_VERSION", "ConfigError", "ScenarioConfig", "evaluate", "load_scenario"]
