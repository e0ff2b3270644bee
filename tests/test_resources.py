"""Where the shipped files are found (marl_ems/resources.py), and that the wheel carries them."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

from conftest import ROOT

from marl_ems import resources
from marl_ems.config import available_scenarios


def test_a_checkout_reads_its_own_folders():
    assert resources.in_checkout()
    assert resources.data_root() == ROOT
    assert resources.scenarios_dir() == ROOT / "scenarios"
    assert "paper_1x2" in available_scenarios()


def test_a_policy_is_found_by_path_or_by_its_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outside the checkout: train/policies/... is not under cwd
    shipped = ROOT / "train" / "policies" / "paper_1x2"
    assert resources.resolve_policy("paper_1x2") == shipped
    assert resources.resolve_policy("train/policies/paper_1x2") == ROOT / "train/policies/paper_1x2"
    (tmp_path / "paper_1x2").mkdir()  # a folder in the working folder wins over the shipped one
    assert resources.resolve_policy("paper_1x2") == Path("paper_1x2")
    assert resources.resolve_policy("no_such_policy") == Path("no_such_policy")
    assert resources.resolve_policy(tmp_path / "gone") == tmp_path / "gone"


def test_the_wheel_carries_the_shipped_files(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True)  # fmt: skip
    (wheel,) = tmp_path.glob("marl_ems-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for rel in resources.SHIPPED:
        # the committed files (a checkout's own .lock and __pycache__ files are not shipped)
        files = subprocess.run(["git", "ls-files", rel], cwd=ROOT, capture_output=True,
                               text=True, check=True).stdout.split()  # fmt: skip
        assert files, rel
        missing = [f for f in files if f"marl_ems/_data/{f}" not in names]
        assert not missing, f"the wheel lacks {missing[:5]}"
    assert "marl_ems/resources.py" in names
