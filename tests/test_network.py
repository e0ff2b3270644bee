"""Generated nets read back with sumolib: the paper's geometry and signal plan."""

from __future__ import annotations

import multiprocessing as mp

import pytest
import sumolib

from marl_ems import network
from marl_ems.config import load_scenario
from marl_ems.network import NetworkBuildError, build_hash, build_scenario


@pytest.fixture(scope="module", params=["paper_1x1", "paper_1x2"])
def built(request, tmp_path_factory):
    cfg = load_scenario(request.param)
    files = build_scenario(cfg, tmp_path_factory.mktemp("cache"))
    net = sumolib.net.readNet(str(files.net), withPrograms=True)
    return cfg, files, net


def test_corridor_lanes_speeds_and_lengths(built):
    cfg, files, net = built
    geo = files.geometry
    assert len(geo.intersections) == cfg.network.intersections
    for edge_id in geo.edges:
        edge = net.getEdge(edge_id)
        assert edge.getLaneNumber() == 2
        for lane in edge.getLanes():
            assert lane.getLength() == pytest.approx(175.0, abs=0.5)
            assert lane.getSpeed() == pytest.approx(15.0)
    # every approach of every intersection (cross streets too) is 175 m, 2 lanes
    for node in net.getNodes():
        if node.getType() == "traffic_light":
            for edge in node.getIncoming():
                assert edge.getLaneNumber() == 2
                assert edge.getLanes()[0].getLength() == pytest.approx(175.0, abs=0.5)


def test_signal_plans_31_green_6_yellow_for_the_corridor(built):
    cfg, files, net = built
    for it in files.geometry.intersections:
        phases = next(iter(net.getTLS(it.tls_id).getPrograms().values())).getPhases()
        green = phases[it.green_phase]
        after = phases[(it.green_phase + 1) % len(phases)]
        assert green.duration == 31 and all(green.state[i] == "G" for i in it.link_indices)
        assert after.duration == 6 and all(after.state[i] == "y" for i in it.link_indices)
        # a direction is red for the other direction's green + yellow: 37 s
        red = sum(p.duration for p in phases if all(p.state[i] == "r" for i in it.link_indices))
        assert red == 37


def test_geometry_stop_lines(built):
    cfg, files, _ = built
    geo = files.geometry
    assert geo.intersections[0].stop_line_x == 0.0
    if cfg.network.intersections == 2:
        assert geo.stop_line_gap == pytest.approx(195.8)
        assert geo.intersections[1].stop_line_x == pytest.approx(-195.8)


def test_cache_reuses_and_rebuilds_on_change(tmp_path):
    cfg = load_scenario("paper_1x2")
    a = build_scenario(cfg, tmp_path)
    mtime = a.net.stat().st_mtime_ns
    assert build_scenario(cfg, tmp_path).net.stat().st_mtime_ns == mtime  # not rebuilt
    # reward and horizon-free fields do not change the files ...
    assert build_hash(load_scenario("paper_1x2", {"nu1": 0.3})) == a.build_hash
    # ... the network does
    other = build_scenario(load_scenario("paper_1x2", {"speed_limit": 13.0}), tmp_path)
    assert other.build_hash != a.build_hash and other.folder != a.folder


def _build(cache: str) -> str:
    return build_scenario(load_scenario("paper_1x2"), cache).build_hash


def test_two_processes_building_the_same_scenario(tmp_path):
    with mp.get_context("spawn").Pool(2) as pool:
        hashes = pool.map(_build, [str(tmp_path)] * 4)
    assert len(set(hashes)) == 1
    assert [p.name for p in tmp_path.iterdir()] == [hashes[0]]  # no half-built leftovers


def test_netgenerate_failure_carries_its_stderr(tmp_path, monkeypatch):
    real = network.netgenerate_args
    monkeypatch.setattr(network, "netgenerate_args", lambda c, o: [*real(c, o), "--no-such-option"])
    with pytest.raises(NetworkBuildError, match="no-such-option"):
        build_scenario(load_scenario("paper_1x1"), tmp_path)
