"""marl-ems tune's audit_prefilter: the weight vectors of the space are audited before any
trial trains, and the search keeps exactly those whose audited optimum meets the criterion
(checked against the audit's own rows); no Ray is started for it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from marl_ems.audit import CLAIM_CAV_GAIN, meets, point, returns, table
from marl_ems.config import RewardConfig
from marl_ems.results import read_rows
from marl_ems.rewards import reward_weights

REPO = Path(__file__).resolve().parents[1]


def test_the_prefilter_keeps_the_vectors_whose_audited_optimum_meets_the_criterion(tmp_path):
    from marl_ems.trainers.tune import AUDITED, set_up

    search = tmp_path / "s.yaml"
    search.write_text(f"""
name: pre
train_config: {REPO}/train/configs/paper_1x1_travel_time.yaml
space:
  reward.w_ev: {{choice: [1.0, 30.0]}}
  ppo.learning_rate: {{choice: [0.0003]}}
num_samples: 1
held_out: [[1, 16], [23.5, 31]]
audit_prefilter: true
audit_seeds: 1
trial: {{total_steps: 2048, eval_every: 2048, workers: 2, eval_workers: 1}}
scheduler: {{type: none}}
""")
    try:
        cfg, out = set_up(search, tmp_path / "out", False, None)
    except ValueError as e:  # no vector passes: the error names the audit folder
        assert "audit_prefilter: no weight vector" in str(e)
        kept_ours: list = []
    else:
        meta = json.loads((out / "search.json").read_text())
        assert "reward.w_ev" not in cfg.space and "ppo.learning_rate" in cfg.space
        kept = [v["reward.w_ev"] for v in next(iter(cfg.space[AUDITED].values()))]
        assert meta["audit"]["dropped"] + len(kept) == 2
        kept_ours = kept
    # the same verdicts from the audit's rows, computed here
    rows = read_rows(tmp_path / "out" / "audit" / "audit.csv")
    assert {r["controller"] for r in rows} >= {"idle", "shockwave", "hold:30"}
    tab = table(rows, 120.0)
    want = []
    for w in (1.0, 30.0):
        nu = RewardConfig(kind="travel_time", w_ev=w, w_cav=1.0)
        pick = np.argmax(returns(tab, "travel_time", reward_weights(nu), 0.999), axis=1)
        if meets(point(tab, pick), 0.01, CLAIM_CAV_GAIN):
            want.append(w)
    assert kept_ours == want
