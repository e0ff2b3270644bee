"""The build step that puts the shipped files (scenarios, training configs, shipped policies,
audits and searches) inside the package as ``marl_ems/_data/``, where an installed wheel finds
them through importlib.resources (marl_ems/resources.py). Everything else is in pyproject.toml."""

import importlib.util
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def shipped() -> tuple[str, ...]:
    """resources.SHIPPED, read without importing the package (its dependencies are not in the
    build environment)."""
    spec = importlib.util.spec_from_file_location("_resources", ROOT / "marl_ems" / "resources.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.SHIPPED


class BuildWithData(build_py):
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install reads the checkout's own folders
        target = Path(self.build_lib) / "marl_ems" / "_data"
        for rel in shipped():
            shutil.copytree(ROOT / rel, target / rel, dirs_exist_ok=True,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".lock"))  # fmt: skip


setup(cmdclass={"build_py": BuildWithData})
