"""`.ci/run` runs the README's two set-up commands exactly as the README writes them."""

from __future__ import annotations

import re

from conftest import ROOT


def readme_setup_commands(text: str) -> list[str]:
    """The command lines of the ```bash blocks of the README's set-up section."""
    section = text.split("\n## Set-up", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    return [line for b in blocks for line in b.splitlines() if line.strip()]


def test_setup_commands_are_found_by_hand_written_example():
    text = "# x\n## Set-up (y)\n\nInstall:\n\n```bash\na && b\n```\n\nTest:\n\n```bash\nc\n```\n## Next\n```bash\nd\n```\n"
    assert readme_setup_commands(text) == ["a && b", "c"]


def test_ci_runs_the_readme_setup_commands_verbatim():
    commands = readme_setup_commands((ROOT / "README.md").read_text())
    assert len(commands) == 2  # install + main job, and the tests
    assert "marl-ems reproduce" in commands[0] and "pytest" in commands[1]
    ci = [ln for ln in (ROOT / ".ci" / "run").read_text().splitlines()
          if ln.strip() and not ln.lstrip().startswith("#")]  # fmt: skip
    for cmd in commands:
        assert cmd in ci, f".ci/run does not run the README's command: {cmd}"
