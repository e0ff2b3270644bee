"""Altered or mismatched policy bundles are refused naming the file (issue 13)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import warnings
from pathlib import Path

import pytest
from conftest import ROOT
from test_cli import cli

from marl_ems.config import load_scenario
from marl_ems.errors import MarlEmsWarning
from marl_ems.policy import BundleError, check_bundle_fits, export_bundle, load_bundle

SHIPPED = ROOT / "train" / "policies" / "paper_1x2"


def copy_bundle(tmp_path: Path, name: str = "b") -> Path:
    dst = tmp_path / name
    dst.mkdir()
    for n in ("policy.pt", "policy.json", "SHA256SUMS"):  # the shipped one is never touched
        shutil.copy(SHIPPED / n, dst / n)
    return dst


def resum(folder: Path) -> None:
    """Rewrite SHA256SUMS to match altered files (what a careless edit would do)."""
    lines = [f"{hashlib.sha256((folder / n).read_bytes()).hexdigest()}  {n}\n"
             for n in ("policy.pt", "policy.json")]  # fmt: skip
    (folder / "SHA256SUMS").write_text("".join(lines))


def edit_json(folder: Path, change) -> None:
    meta = json.loads((folder / "policy.json").read_text())
    change(meta)
    (folder / "policy.json").write_text(json.dumps(meta))
    resum(folder)


def test_the_copy_loads(tmp_path):
    params, meta = load_bundle(copy_bundle(tmp_path))
    assert meta["scenario"]["name"] == "paper_1x2" and "log_std" in params


@pytest.mark.parametrize("name", ["policy.pt", "policy.json"])
def test_truncated_or_flipped_files_are_refused_by_their_sha256(tmp_path, name):
    b = copy_bundle(tmp_path)
    data = (b / name).read_bytes()
    (b / name).write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(BundleError, match=rf"{b / name} does not match its SHA-256"):
        load_bundle(b)
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0x01  # one bit
    (b / name).write_bytes(bytes(flipped))
    with pytest.raises(BundleError, match=rf"{b / name} does not match its SHA-256"):
        load_bundle(b)


def test_damage_behind_a_rewritten_sha256_is_refused_naming_the_file(tmp_path):
    b = copy_bundle(tmp_path)
    data = (b / "policy.pt").read_bytes()
    (b / "policy.pt").write_bytes(data[: len(data) // 2])
    resum(b)
    with pytest.raises(BundleError, match=rf"{b / 'policy.pt'} could not be read safely"):
        load_bundle(b)
    b = copy_bundle(tmp_path, "j")
    text = (b / "policy.json").read_text()
    (b / "policy.json").write_text(text[: len(text) // 2])
    resum(b)
    with pytest.raises(BundleError, match=rf"{b / 'policy.json'}: not valid JSON"):
        load_bundle(b)
    b = copy_bundle(tmp_path, "s")
    sums = (b / "SHA256SUMS").read_text()
    (b / "SHA256SUMS").write_text(sums[:30])
    with pytest.raises(BundleError, match=rf"{b / 'SHA256SUMS'}: line 1 is not"):
        load_bundle(b)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_weights_are_refused(tmp_path, value):
    import torch

    b = copy_bundle(tmp_path)
    tensors = torch.load(b / "policy.pt", weights_only=True)
    tensors["action_net.bias"][0] = value
    torch.save(tensors, b / "policy.pt")
    resum(b)
    with pytest.raises(BundleError, match=r"policy\.pt: parameters \['action_net.bias'\] hold NaN"):
        load_bundle(b)


def test_features_other_than_the_envs_are_refused(tmp_path):
    b = copy_bundle(tmp_path)

    def swap(meta):  # the same count (the weights fit), another order
        f = meta["observation"]["features"]
        f[0], f[1] = f[1], f[0]

    edit_json(b, swap)
    _, meta = load_bundle(b)  # the bundle itself is intact
    with pytest.raises(BundleError, match=r"policy\.json: the policy takes the observation"):
        check_bundle_fits(meta, load_scenario("paper_1x2"), b)
    # the env with a slot indicator gives 11 features: refused too, before any SUMO
    _, meta = load_bundle(copy_bundle(tmp_path, "ok"))
    with pytest.raises(BundleError, match=r"slot_0"):
        check_bundle_fits(meta, load_scenario("paper_1x2", {"slot_indicator": True}), b)
    out = tmp_path / "results"
    from marl_ems.evaluate import evaluate

    with pytest.raises(BundleError, match="the policy takes the observation"):
        evaluate("paper_1x2", [f"rl:{b}"], grid="1,16", seeds=1, workers=1, out=out,
                 progress=False)  # fmt: skip
    assert not (out / "paper_1x2" / "episodes.csv").exists()


def test_another_scenarios_bundle_warns_or_is_refused_with_strict(tmp_path):
    b = copy_bundle(tmp_path)
    edit_json(b, lambda m: m["scenario"].update(name="paper_1x1"))
    _, meta = load_bundle(b)
    cfg = load_scenario("paper_1x2")
    with pytest.warns(MarlEmsWarning, match=r"trained on scenario 'paper_1x1', not 'paper_1x2'"):
        check_bundle_fits(meta, cfg, b)
    with pytest.raises(BundleError, match=r"not 'paper_1x2' \(refused with --strict\)"):
        check_bundle_fits(meta, cfg, b, strict=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its own scenario: no warning
        check_bundle_fits(load_bundle(SHIPPED)[1], cfg, SHIPPED)
    # the command line: one warning line and a result; --strict: refused, exit 2
    args = ("evaluate", "--controllers", f"rl:{b}", "--grid", "1,16", "--seeds", "1",
            "--workers", "1", "--out", str(tmp_path / "r"))  # fmt: skip
    p = cli(*args)
    assert p.returncode == 0, p.stderr
    assert (
        "marl-ems: warning: policy " in p.stderr and "trained on scenario 'paper_1x1'" in p.stderr
    )
    p = cli(*args[:-1], str(tmp_path / "strict"), "--strict")
    assert p.returncode == 2 and "refused with --strict" in p.stderr, p.stderr
    p = cli("rollout", "--controller", f"rl:{b}", "--strict")
    assert p.returncode == 2 and "refused with --strict" in p.stderr, p.stderr


def test_exported_bundles_get_the_umasks_modes(tmp_path):
    import torch

    tensors = torch.load(SHIPPED / "policy.pt", weights_only=True)
    old = os.umask(0o022)
    try:
        folder = export_bundle(tensors, tmp_path / "pol", {"scenario": {"name": "paper_1x2"}})
    finally:
        os.umask(old)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o755  # mkdtemp's 0700 before
    for n in ("policy.pt", "policy.json", "SHA256SUMS"):
        assert stat.S_IMODE((folder / n).stat().st_mode) == 0o644, n
    load_bundle(folder)


def test_bounds_other_than_the_envs_are_refused(tmp_path):
    """The same feature names with other bounds: refused too (issue 22)."""
    b = copy_bundle(tmp_path)

    def narrow(meta):  # p_ev and p_cav clipped to +-1 instead of +-3: another scaling
        for side in ("low", "high"):
            meta["observation"][side][6] /= 3
            meta["observation"][side][8] /= 3

    edit_json(b, narrow)
    _, meta = load_bundle(b)
    with pytest.raises(BundleError, match=r"policy\.json: the policy's observation bounds "
                       r"\(low\) are not scenario 'paper_1x2''s: p_ev -1 \(scenario: -3\), "
                       r"p_cav -1 \(scenario: -3\)"):  # fmt: skip
        check_bundle_fits(meta, load_scenario("paper_1x2"), b)
    b = copy_bundle(tmp_path, "short")
    edit_json(b, lambda m: m["observation"].update(high=[1.0] * 9))
    with pytest.raises(BundleError, match=r"bounds \(high\) are \[1\.0, .*not 10 numbers"):
        check_bundle_fits(load_bundle(b)[1], load_scenario("paper_1x2"), b)


def test_a_bundle_records_its_scaling_and_another_scenario_scaling_is_refused(tmp_path):
    import torch

    params, meta = load_bundle(SHIPPED)
    state = {k: torch.from_numpy(v) for k, v in params.items()}
    keep = {k: meta[k] for k in ("scenario", "training") if k in meta}
    cfg = load_scenario("paper_1x2")
    b = export_bundle(state, tmp_path / "new", keep, cfg)
    _, new = load_bundle(b)
    assert new["observation"]["scale"] == {
        "vehicles.ems_speed": cfg.vehicles.ems_speed, "agents.sensor_range": 100.0,
        "agents.v2v_range": 300.0, "network.lanes": 2.0, "position_scale_m": 200.0}  # fmt: skip
    check_bundle_fits(new, cfg, b)  # its own scenario: fits
    for key, value, says in (
        ("vehicles.ems_speed", 20.0, r"vehicles\.ems_speed 35 \(scenario: 20\)"),
        ("agents.sensor_range", 50.0, r"agents\.sensor_range 100 \(scenario: 50\)"),
    ):
        other = load_scenario("paper_1x2", {key: value})
        with pytest.raises(BundleError, match=rf"policy\.json: the policy's observation was "
                           rf"scaled by {says}: scenario 'paper_1x2' scales"):  # fmt: skip
            check_bundle_fits(new, other, b)
    # the shipped bundles, written before the scale was recorded: names and bounds suffice
    check_bundle_fits(meta, load_scenario("paper_1x2", {"vehicles.ems_speed": 20.0}), SHIPPED)
