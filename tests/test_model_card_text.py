"""Model cards read as text: settings as lists of keys and values (no JSON dicts), counts in
the singular where one ("1 seed"). A card of a copy of the shipped paper_1x1 bundle, made with
one seed in a real sweep (the baselines' rows reused from the bundle's evaluation folder)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from marl_ems.analysis.model_card import _count, _settings, _value, search_lines

ROOT = Path(__file__).resolve().parent.parent
JSON_DICT = re.compile(r"\{\s*\"")  # what json.dumps of a dict starts with


def test_settings_are_keys_and_values():
    assert _settings({"start.x_a": [1.0, 61.0], "reward.nu1": 0.1, "sim.end_on_clear": False}) == (
        "`start.x_a` = [1, 61], `reward.nu1` = 0.1, `sim.end_on_clear` = false"
    )
    assert _settings({"rllib": {"lr": 0.0003}}) == "`rllib.lr` = 0.0003"
    assert _settings({"cav_*": "cav"}, " -> ") == "`cav_*` -> cav" and _settings({}) == "none"
    assert _value([[8.5, 23.5], [16.0, 31.0]]) == "[(8.5, 23.5), (16, 31)]"
    assert _count(1, "seed") == "1 seed" and _count(5, "seed") == "5 seeds"
    assert _count(1, "setting") == "1 setting" and _count("?", "seed") == "? seeds"


@pytest.mark.parametrize("scen", ["paper_1x1", "paper_1x2"])
def test_search_lines_of_the_shipped_searches(scen):
    search = ROOT / "train" / "search" / scen
    if not (search / "trials.csv").exists():
        pytest.skip(f"no shipped search for {scen}")
    text = "\n".join(search_lines(search))
    assert "Best trial" in text and not JSON_DICT.search(text) and "[[" not in text
    assert "`ppo.learning_rate` = " in text


@pytest.mark.slow
def test_a_card_with_one_seed(tmp_path):
    from marl_ems.cards import write_model_card

    src = ROOT / "train" / "policies" / "paper_1x1"
    policy = tmp_path / "paper_1x1"
    shutil.copytree(src, policy)
    card = write_model_card(policy, seeds=1, workers=2).read_text()
    assert "1 seed" in card and "1 seeds" not in card
    assert "settings x 1 seed)" in card
    assert not JSON_DICT.search(card), [ln for ln in card.splitlines() if JSON_DICT.search(ln)]
    assert "- PPO settings: `batch_size` = " in card
