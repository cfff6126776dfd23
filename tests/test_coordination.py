"""Coordination end to end: two phones of one rendered room through the real stack (gateway, decoders, vio
engines, selectors, the space's global map as a process of its own, real H.264, Zenoh and SQLite), scored
against the exact ground truth, then both join the saved space again after the stack restarted. On the
authenticated bus ``make demo`` runs: mutual TLS on every link, a router ruled for each device and the space.

Short on purpose (10 s per device, lockstep): the figures of record come from ``arcoord bench coordination``;
here the bounds are a little looser than its targets, and what must never happen (a false merge) is exact.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
from rich.console import Console

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from arcoord.device.synth.photometric import Photometry
    from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, synthesize

    root = tmp_path_factory.mktemp("scene2")
    config = SynthConfig(devices=(DeviceSpec(name="dev0", trajectory="walk", seconds=10.0, seed=11),
                                  DeviceSpec(name="dev1", trajectory="walk", seconds=9.0, seed=12, delay_s=1.0)),
                         photometry=Photometry(motion_blur=False), scene_seed=8)  # fmt: skip
    synthesize(config, root)
    return root


def test_two_phones_share_one_frame_and_each_others_anchors(scene, orb_vocabulary, tmp_path):
    from arcoord.cli import coordination

    devices = coordination.read_scene(scene)
    assert [d.name for d in devices] == ["dev0", "dev1"] and devices[1].start_s == pytest.approx(1.0, abs=0.05)
    overlap = devices[1].first_overlap_s
    assert overlap is not None and overlap >= 1.0  # from the renderer's record of the surfaces each frame sees
    options = SimpleNamespace(vocabulary=orb_vocabulary, engines="vio", seconds=0.0, rejoin_seconds=4.0,
                              frame_timeout=3.0, record=tmp_path / "space.rec", bus="tenants")  # fmt: skip
    r = coordination.run_mode("lockstep", devices, options, Console(quiet=True), "shipped", tmp_path)
    assert r["constraints"]["false"] == 0 and r["constraints"]["checked"] > 0
    dev0, dev1 = r["devices"]["dev0"], r["devices"]["dev1"]
    assert dev0["first_aligned_s"] is not None and dev1["first_aligned_s"] is not None
    assert dev1["time_to_alignment_s"] < 3.0
    for d in (dev0, dev1):
        assert d["alignment_error_m"]["p90"] < 0.05 and d["alignment_error_deg"]["p90"] < 2.0
        assert d["ate_m"] < 0.05 and d["valid_share_from_overlap_2s"] > 0.8
        assert d["jump_m"].get("max", 0.0) < 0.02
    # each phone's anchor, shown by the other, where its host put it in the world
    cross = [v for seen in r["anchors"].values() for v in seen.values() if not v["host"]]
    assert len(r["anchors"]) == 2 and cross and all(v["error_m"]["p50"] < 0.05 for v in cross)
    # the saved space: after a restart, both phones (new ids) are placed again and see the first run's anchors
    again = r["rejoined"]
    assert set(again) == {"dev0-again", "dev1-again"}
    assert all(d["first_aligned_s"] is not None and d["time_to_alignment_s"] < 3.0 for d in again.values())
    rejoined = [v for seen in r["anchors"].values() for k, v in seen.items() if k.endswith("(rejoined)")]
    assert rejoined and all(v["error_m"]["p50"] < 0.05 for v in rejoined if v["error_m"].get("n"))
    # what the run recorded, replayed into a global map process of its own (`arcoord bench globalmap`)
    from arcoord.cli.globalmap_bench import run_globalmap_bench

    args = SimpleNamespace(recording=[options.record], devices=3, minutes=0.4, stagger=3.0, vocabulary=orb_vocabulary,
                           json=tmp_path / "globalmap.json", plot=None)  # fmt: skip
    assert run_globalmap_bench(args) == 0
    report = json.loads(args.json.read_text())
    assert report["keyframes_received"] > 0 and report["nodes"] > 0 and report["keyframes_dropped"] == 0
    assert report["retrieval_s"]["p50"] is not None and report["cpu_ms_per_keyframe"] > 0
    assert args.json.with_suffix(".png").is_file()
