"""The benchmark suite: rendered once, reused on reruns, split by whole sequence."""

from __future__ import annotations

import pytest

from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.errors import SynthesisError
from arcoord.device.synth.camera import PinholeCamera
from arcoord.device.synth.photometric import Photometry
from arcoord.device.synth.sequence import DeviceSpec
from arcoord.device.synth.suite import SUITE, SuiteEntry, read_split, render_suite

TINY = PinholeCamera.from_fov(80, 60, 70.0)


def tiny_suite(seed: int = 0) -> tuple[SuiteEntry, ...]:
    one = (DeviceSpec(name="dev0", trajectory="arc", seconds=3.0),)
    two = (
        DeviceSpec(name="dev0", trajectory="walk", seconds=3.0, seed=1),
        DeviceSpec(name="dev1", trajectory="walk", seconds=3.0, seed=2, delay_s=1.0),
    )
    return (
        SuiteEntry("a", one, Photometry.ideal(), "train", "tiny", scene_seed=seed, camera=TINY, fps=2.0),
        SuiteEntry("b", two, Photometry.ideal(), "test", "tiny pair", camera=TINY, fps=2.0),
    )


def test_suite_renders_once_and_reuses_the_cache(tmp_path):
    first = render_suite(tmp_path, None, jobs=1, suite=tiny_suite())
    assert [s["cached"] for s in first["sequences"]] == [False, False]
    assert read_split(tmp_path) == {"train": ["a"], "test": ["b"]}
    assert len(read_euroc(tmp_path / "a")) == 6 and len(read_euroc(tmp_path / "b" / "dev1")) == 6
    stamp = (tmp_path / "a" / "mav0" / "cam0" / "data.csv").stat().st_mtime_ns
    again = render_suite(tmp_path, None, jobs=1, suite=tiny_suite())
    assert [s["cached"] for s in again["sequences"]] == [True, True]
    assert (tmp_path / "a" / "mav0" / "cam0" / "data.csv").stat().st_mtime_ns == stamp
    # A changed entry is rendered anew; the unchanged one stays cached.
    changed = render_suite(tmp_path, None, jobs=1, suite=tiny_suite(seed=5))
    assert [s["cached"] for s in changed["sequences"]] == [False, True]
    held = render_suite(tmp_path, None, jobs=1, suite=tiny_suite(seed=5), held_out={"a"})
    assert read_split(tmp_path) == {"train": ["b"], "test": ["a"]}
    assert all(s["cached"] for s in held["sequences"]), "the split is not part of what is rendered"


def test_standard_suite_shape():
    names = [e.name for e in SUITE]
    assert {"arc", "house", "walk"} <= set(names)
    real = [e for e in SUITE if e.needs_real and len(e.devices) == 1]
    assert len(real) >= 3
    assert sorted(len(e.devices) for e in SUITE if len(e.devices) > 1) == [2, 3]
    for e in SUITE:
        assert all(30.0 <= d.seconds <= 60.0 for d in e.devices), e.name
        assert e.split in ("train", "test")
    assert {e.split for e in SUITE} == {"train", "test"}
    assert any(e.photometry.lighting for e in SUITE) and any(e.photometry.motion_blur for e in SUITE)


def test_suite_refuses_real_entries_without_the_trajectories(tmp_path):
    with pytest.raises(SynthesisError, match="--trajectories"):
        render_suite(tmp_path, None, only=["room1"])


def test_config_hash_ignores_fields_left_at_their_defaults():
    from dataclasses import replace

    from arcoord.device.synth.suite import config_hash

    entry = tiny_suite()[0]
    config = entry.config(None)
    same = replace(config, devices=(replace(config.devices[0], offset_m=(0.0, 0.0, 0.0)),))
    moved = replace(config, devices=(replace(config.devices[0], offset_m=(1.0, 0.0, 0.0)),))
    assert config_hash(same) == config_hash(config)
    assert config_hash(moved) != config_hash(config)
    assert config_hash(replace(config, fps=3.0)) != config_hash(config)


def test_training_set_is_all_training_and_apart_from_the_benchmark_suite(tmp_path):
    from arcoord.device.synth.suite import SUITES, TRAINING

    assert SUITES == {"standard": SUITE, "training": TRAINING}
    assert {e.split for e in TRAINING} == {"train"}
    assert not {e.name for e in TRAINING} & {e.name for e in SUITE}
    assert any(e.scene_style == "plain" for e in TRAINING)
    assert TRAINING[-1].config(None).scene_style == "plain"
    assert {e.scene_style for e in SUITE} == {"textured"}  # the benchmark renders are unchanged
    # the real trajectories checked are those of the entries asked for
    folder = tmp_path / "trajectories"
    folder.mkdir()
    (folder / "table_02.txt").write_text("# only its presence is checked before rendering\n")
    with pytest.raises(SynthesisError, match=r"lacks \['table_03.txt'\]"):
        render_suite(tmp_path / "out", folder, only=["t-table2", "t-table3"], suite=TRAINING)
