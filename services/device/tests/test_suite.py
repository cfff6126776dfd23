"""The benchmark suite: rendered once, reused on reruns, split by whole sequence."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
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
    from arcoord.device.synth.suite import config_hash

    entry = tiny_suite()[0]
    config = entry.config(None)
    same = replace(config, devices=(replace(config.devices[0], offset_m=(0.0, 0.0, 0.0)),))
    moved = replace(config, devices=(replace(config.devices[0], offset_m=(1.0, 0.0, 0.0)),))
    assert config_hash(same) == config_hash(config)
    assert config_hash(moved) != config_hash(config)
    in_room_0 = replace(config, devices=(replace(config.devices[0], room=0),), shared_textures=False)
    assert config_hash(in_room_0) == config_hash(config)
    assert config_hash(replace(config, shared_textures=True)) != config_hash(config)
    assert config_hash(replace(config, fps=3.0)) != config_hash(config)


def test_training_set_is_all_training_and_apart_from_the_benchmark_suite(tmp_path):
    from arcoord.device.synth.suite import COORDINATION, SUITES, TRAINING

    assert SUITES == {"standard": SUITE, "training": TRAINING, "coordination": COORDINATION}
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


def test_standard_suite_config_hashes_are_unchanged():
    """Options added since (rooms, shared textures, ...) left at their defaults keep every cached render valid."""
    from arcoord.device.synth.suite import config_hash

    folder = Path("/shared/data/trajectories")  # the hash holds the trajectory path: a fixed one
    hashes = {e.name: config_hash(e.config(folder)) for e in SUITE}
    assert hashes == {
        "arc": "09b1213ca637cb18",
        "house": "39b8c5c0b6e13989",
        "walk": "270da8ef0d55d917",
        "room1": "6de058730e2d6559",
        "table1": "9c591f66215a0959",
        "room2": "be9cae3681fab6d5",
        "v101": "b1aab7650e1c61b4",
        "multi2": "f96e1a320664c4f3",
        "multi3": "df7ed41a6455b5ef",
    }


def test_coordination_set_shape(tmp_path):
    from arcoord.device.synth.sequence import build_world
    from arcoord.device.synth.suite import COORDINATION

    entries = {e.name: e for e in COORDINATION}
    assert set(entries) == {"coord-table", "coord-vicon", "apart-walk", "apart-table", "alias"}
    assert not set(entries) & {e.name for e in SUITE}
    for e in COORDINATION:
        assert e.split == "test" and len(e.devices) >= 2 and all(d.seconds == 30.0 for d in e.devices), e.name
        rooms = {d.room for d in e.devices}
        assert rooms == ({0} if e.name.startswith("coord") else {0, 1}), e.name
        assert e.shared_textures == (e.name == "alias")
    assert [d.trajectory for d in entries["coord-table"].devices] == ["table_02.txt", "table_03.txt", "table_04.txt"]
    assert [d.delay_s for d in entries["coord-table"].devices] == [0.0, 2.0, 4.0]
    # A built-in path among real ones is neither prefixed with the folder nor looked for in it.
    assert entries["alias"].real_trajectories == {"table_01.txt"}
    config = entries["alias"].config(tmp_path)
    assert [d.trajectory for d in config.devices] == ["walk", str(tmp_path / "table_01.txt")]
    assert config.shared_textures
    with pytest.raises(SynthesisError, match=r"lacks \['table_01.txt'\]"):
        render_suite(tmp_path / "out", tmp_path, only=["alias"], suite=COORDINATION)
    world = build_world(entries["apart-walk"].config(None))
    assert world.rooms[1].bounds_min_m[0] > world.rooms[0].bounds_max_m[0] + 4.0, "the rooms stand apart"


def test_coordination_scenes_overlap_or_never_as_they_say(trajectory_path):
    """From the surfaces record (5 FPS here, no images): every pair of a coord scene comes to share 0.2 of
    its patches; the apart and alias scenes never share one; the alias rooms are papered alike."""
    from arcoord.device.synth.sequence import build_world
    from arcoord.device.synth.suite import COORDINATION
    from arcoord.device.synth.visibility import first_overlap, patch_layout, surfaces_of_device

    folder = trajectory_path("table_01.txt").parent
    for entry in COORDINATION:
        config = replace(entry.config(folder), fps=5.0)
        world = build_world(config)
        layout = patch_layout(world.rooms)
        records = [surfaces_of_device(config, world, layout, i) for i in range(len(config.devices))]
        for a, b in itertools.combinations(records, 2):
            if entry.name.startswith("coord"):
                assert first_overlap(a, b) is not None, entry.name
            else:
                assert not set(a.patch_ids.tolist()) & set(b.patch_ids.tolist()), entry.name
        if entry.name == "alias":
            room_0, room_1 = world.rooms[0], world.rooms[1]
            assert [q.texture for q in room_0.quads] == [q.texture for q in room_1.quads]
            sizes_m = [r.bounds_max_m - r.bounds_min_m for r in (room_0, room_1)]
            assert np.abs(sizes_m[0] - sizes_m[1]).max() > 0.4
