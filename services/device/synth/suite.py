"""The standard benchmark suite: the sequences every arcoord benchmark runs on, rendered once and cached.

Three paths that mirror the paper's experiments (arc, house, handheld walk), four driven by real
recorded motion (TUM-VI room, RPNG AR table, EuRoC Vicon room), a 2-device and a 3-device scene.
Some carry blur and lighting stress. Each entry is marked ``train`` or ``test`` as a whole
sequence (never split by frames: neighbouring frames leak). A finished entry holds a ``.complete``
file with the hash of its configuration; a rerun skips entries whose hash still matches.

Two more sets stand beside it (``SUITES``): ``training`` (more recordings for the learned selector)
and ``coordination`` (multi-device scenes whose devices do or never see the same surfaces, for the
global map's benchmark).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import yaml

from arcoord.common.errors import SynthesisError

from .camera import PinholeCamera
from .photometric import LightingChange, Photometry
from .sequence import DeviceSpec, SynthConfig, synthesize, to_plain
from .trajectories import TRAJECTORIES

log = logging.getLogger(__name__)


_BLUR = Photometry()
_STRESS = Photometry(
    lighting=(
        LightingChange(start_s=12.0, duration_s=6.0, gain=0.35, ramp_s=1.0),  # lights dimmed
        LightingChange(start_s=26.0, duration_s=2.5, gain=0.55, ramp_s=0.05, flicker_hz=3.0),  # flicker
    ),
    exposure_max_s=0.03,
)
_CLEAN = Photometry(motion_blur=False)


@dataclass(frozen=True)
class SuiteEntry:
    """One sequence or scene of the suite."""

    name: str
    devices: tuple[DeviceSpec, ...]
    photometry: Photometry
    split: str  # "train" or "test"
    stress: str  # what makes it hard, for people reading the manifest
    scene_seed: int = 0
    needs_real: bool = False
    camera: PinholeCamera = field(default_factory=PinholeCamera.from_fov)
    fps: float = 30.0
    scene_style: str = "textured"
    shared_textures: bool = False

    def config(self, trajectories_dir: Path | None) -> SynthConfig:
        devices = self.devices
        if self.needs_real:
            if trajectories_dir is None:
                raise SynthesisError(f"suite entry {self.name} needs the shared real trajectories (--trajectories)")
            devices = tuple(
                d if d.trajectory in TRAJECTORIES else replace(d, trajectory=str(Path(trajectories_dir) / d.trajectory))
                for d in devices
            )
        return SynthConfig(
            devices=devices,
            fps=self.fps,
            camera=self.camera,
            photometry=self.photometry,
            scene_seed=self.scene_seed,
            scene_style=self.scene_style,
            shared_textures=self.shared_textures,
        )

    @property
    def real_trajectories(self) -> set[str]:
        """File names of the shared real trajectories the entry reads (built-in paths need none)."""
        if not self.needs_real:
            return set()
        return {Path(d.trajectory).name for d in self.devices if d.trajectory not in TRAJECTORIES}


def _one(trajectory: str, seconds: float, start_s: float = 0.0, seed: int = 0) -> tuple[DeviceSpec, ...]:
    return (DeviceSpec(name="dev0", trajectory=trajectory, seconds=seconds, start_s=start_s, seed=seed),)


SUITE: tuple[SuiteEntry, ...] = (
    SuiteEntry("arc", _one("arc", 30.0), _CLEAN, "test", "simple robot-arm arc, no blur", scene_seed=1),
    SuiteEntry(
        "house", _one("house", 40.0), _BLUR, "train", "sharp turns and altitude changes, motion blur", scene_seed=2
    ),
    SuiteEntry(
        "walk",
        _one("walk", 45.0, seed=3),
        _STRESS,
        "train",
        "handheld walk, blur, dimmed lights and flicker",
        scene_seed=3,
    ),
    SuiteEntry(
        "room1",
        _one("dataset-room1_512_16.txt", 45.0, start_s=8.0, seed=4),
        _BLUR,
        "train",
        "real TUM-VI handheld motion, blur",
        scene_seed=4,
        needs_real=True,
    ),
    SuiteEntry(
        "table1",
        _one("table_01.txt", 40.0, start_s=5.0, seed=5),
        _STRESS,
        "train",
        "real AR-table handheld motion, lighting stress",
        scene_seed=5,
        needs_real=True,
    ),
    SuiteEntry(
        "room2",
        _one("dataset-room2_512_16.txt", 40.0, start_s=10.0, seed=6),
        _BLUR,
        "test",
        "real TUM-VI handheld motion, blur",
        scene_seed=6,
        needs_real=True,
    ),
    SuiteEntry(
        "v101",
        _one("V1_01_easy.txt", 40.0, start_s=2.0, seed=7),
        _STRESS,
        "test",
        "real EuRoC drone motion, lighting stress",
        scene_seed=7,
        needs_real=True,
    ),
    SuiteEntry(
        "multi2",
        (
            DeviceSpec(name="dev0", trajectory="walk", seconds=30.0, seed=11),
            DeviceSpec(name="dev1", trajectory="walk", seconds=30.0, seed=12, delay_s=3.0),
        ),
        _BLUR,
        "test",
        "two handheld walks in one room, the second starting 3 s later",
        scene_seed=8,
    ),
    SuiteEntry(
        "multi3",
        (
            DeviceSpec(name="dev0", trajectory="dataset-room1_512_16.txt", seconds=30.0, start_s=30.0, seed=21),
            DeviceSpec(
                name="dev1", trajectory="dataset-room2_512_16.txt", seconds=30.0, start_s=30.0, seed=22, delay_s=2.0
            ),
            DeviceSpec(
                name="dev2", trajectory="dataset-room3_512_16.txt", seconds=30.0, start_s=30.0, seed=23, delay_s=4.0
            ),
        ),
        _BLUR,
        "test",
        "three real TUM-VI walks of one room, staggered starts",
        scene_seed=9,
        needs_real=True,
    ),
)


# More recordings for the learned selector only (``arcoord dataset suite --set training``): other windows of
# the real motions, other rooms and seeds, the low-texture room; every one is ``train``. The benchmark suite
# above stays the one every figure is quoted on; these never enter it.
TRAINING: tuple[SuiteEntry, ...] = tuple(
    SuiteEntry(
        name,
        _one(trajectory, 30.0, start_s=start_s, seed=seed),
        photometry,
        "train",
        stress,
        scene_seed=seed,
        needs_real=trajectory.endswith(".txt"),
        scene_style=style,
    )  # fmt: skip
    for name, trajectory, start_s, photometry, stress, seed, style in (
        ("t-room3", "dataset-room3_512_16.txt", 5.0, _BLUR, "real TUM-VI handheld motion, blur", 31, "textured"),
        ("t-room1b", "dataset-room1_512_16.txt", 75.0, _STRESS, "TUM-VI room1 later, lighting stress", 32, "textured"),
        ("t-room2b", "dataset-room2_512_16.txt", 70.0, _BLUR, "TUM-VI room2 later, blur", 33, "textured"),
        ("t-table2", "table_02.txt", 10.0, _STRESS, "real AR-table motion, lighting stress", 34, "textured"),
        ("t-table3", "table_03.txt", 60.0, _BLUR, "real AR-table motion, blur", 35, "textured"),
        ("t-v201", "V2_01_easy.txt", 10.0, _STRESS, "real EuRoC drone motion, lighting stress", 36, "textured"),
        ("t-house2", "house", 0.0, _STRESS, "sharp turns, lighting stress", 37, "textured"),
        ("t-plain", "walk", 0.0, _BLUR, "handheld walk in the low-texture room, blur", 38, "plain"),
    )
)


# Scenes for the global map's coordination benchmark (``--set coordination``), every one ``test``: two
# where every pair of devices comes to see the same surfaces (one room), three where they never do (a
# room each, placed apart), the last with both rooms papered alike. Which surfaces each frame sees is in
# each device's ``mav0/cam0/surfaces.npz`` (``visibility``); the first-overlap times below are measured
# from it at 30 FPS (0.2 of the patches shared, ``visibility.first_overlap``), on the shared clock.
COORDINATION: tuple[SuiteEntry, ...] = (
    SuiteEntry(
        "coord-table",
        (
            DeviceSpec(name="dev0", trajectory="table_02.txt", seconds=30.0, start_s=5.0, seed=51),
            DeviceSpec(name="dev1", trajectory="table_03.txt", seconds=30.0, start_s=5.0, seed=52, delay_s=2.0),
            DeviceSpec(name="dev2", trajectory="table_04.txt", seconds=30.0, start_s=5.0, seed=53, delay_s=4.0),
        ),
        _BLUR,
        "test",
        "three real AR-table motions around one table, staggered by 2 s; each overlaps the others as it starts",
        scene_seed=50,
        needs_real=True,
    ),
    SuiteEntry(
        "coord-vicon",
        (
            DeviceSpec(name="dev0", trajectory="V1_01_easy.txt", seconds=30.0, start_s=40.0, seed=61),
            DeviceSpec(name="dev1", trajectory="V2_01_easy.txt", seconds=30.0, start_s=55.0, seed=62, delay_s=2.0),
        ),
        _BLUR,
        "test",
        "two real EuRoC drone flights of one Vicon room; they first see the same surfaces ~9 s in",
        scene_seed=60,
        needs_real=True,
    ),
    SuiteEntry(
        "apart-walk",
        (
            DeviceSpec(name="dev0", trajectory="walk", seconds=30.0, seed=71),
            DeviceSpec(
                name="dev1", trajectory="walk", seconds=30.0, seed=72, delay_s=2.0, room=1, offset_m=(12.0, 0.0, 0.0)
            ),
        ),
        _BLUR,
        "test",
        "two handheld walks in two rooms 12 m apart: never the same surfaces",
        scene_seed=70,
    ),
    SuiteEntry(
        "apart-table",
        (
            DeviceSpec(name="dev0", trajectory="table_01.txt", seconds=30.0, start_s=40.0, seed=91),
            DeviceSpec(
                name="dev1",
                trajectory="table_04.txt",
                seconds=30.0,
                start_s=60.0,
                seed=92,
                delay_s=2.0,
                room=1,
                offset_m=(15.0, 0.0, 0.0),
            ),
        ),
        _BLUR,
        "test",
        "two real AR-table motions in two rooms 15 m apart: never the same surfaces",
        scene_seed=90,
        needs_real=True,
    ),
    SuiteEntry(
        "alias",
        (
            DeviceSpec(name="dev0", trajectory="walk", seconds=30.0, seed=81),
            DeviceSpec(
                name="dev1",
                trajectory="table_01.txt",
                seconds=30.0,
                start_s=20.0,
                seed=82,
                delay_s=2.0,
                room=1,
                offset_m=(15.0, 0.0, 0.0),
            ),
        ),
        _BLUR,
        "test",
        "two rooms papered with the same photographs in the same order, of other sizes and furniture: "
        "never the same surfaces, yet look-alike views",
        scene_seed=81,
        needs_real=True,
        shared_textures=True,
    ),
)
SUITES = {"standard": SUITE, "training": TRAINING, "coordination": COORDINATION}


def _non_default(obj):
    """A plain copy of a dataclass tree without the fields left at their defaults.

    So an option added later with a default that keeps the old behaviour does not invalidate
    the renders already cached.
    """
    if dataclasses.is_dataclass(obj):
        out = {}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = dataclasses.MISSING
            if default is not dataclasses.MISSING and to_plain(value) == to_plain(default):
                continue
            out[f.name] = _non_default(value)
        return out
    if isinstance(obj, (list, tuple)):
        return [_non_default(v) for v in obj]
    return to_plain(obj)


def config_hash(config: SynthConfig) -> str:
    """A stable hash of what defines a render (fields at their defaults left out) and the format version."""
    doc = {"format": 2, "config": _non_default(config)}  # bump when the renderer's output changes
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _render_entry(entry: SuiteEntry, config: SynthConfig, out: Path, digest: str, queue=None) -> dict:
    """Render one entry into ``out`` (through a ``.partial`` folder) and return its manifest row."""
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    t0 = time.perf_counter()

    def progress(done, total):
        if queue is not None:
            queue.put((entry.name, done, total))

    results = synthesize(config, partial, progress=progress)
    seconds = time.perf_counter() - t0
    shutil.rmtree(out, ignore_errors=True)
    partial.rename(out)
    frames = sum(r.frames for r in results)
    row = {"frames": frames, "render_s": round(seconds, 1), "fps": round(frames / seconds, 2)}
    (out / ".complete").write_text(json.dumps({"hash": digest, **row}))
    return row


def _is_cached(out: Path, digest: str) -> dict | None:
    marker = out / ".complete"
    if not marker.is_file():
        return None
    info = json.loads(marker.read_text())
    return info if info.get("hash") == digest else None


def render_suite(
    out_dir: Path,
    trajectories_dir: Path | None,
    only: list[str] | None = None,
    jobs: int = 2,
    on_progress: Callable[[str, int, int], None] | None = None,
    held_out: set[str] | None = None,
    suite: tuple[SuiteEntry, ...] = SUITE,
) -> dict:
    """Render (or reuse) every suite entry into ``out_dir`` and write ``suite.yaml``; returns the manifest.

    ``held_out`` replaces the suite's own test split with these names (the rest become training).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [e.name for e in suite]
    if held_out is not None:
        unknown = sorted(set(held_out) - set(names))
        if unknown:
            raise SynthesisError(f"held-out names {unknown} are not suite entries; known: {names}")
        suite = tuple(replace(e, split="test" if e.name in held_out else "train") for e in suite)
    entries = [e for e in suite if not only or e.name in only]
    if only and len(entries) != len(set(only)):
        unknown = sorted(set(only) - set(names))
        raise SynthesisError(f"unknown suite entries {unknown}; known: {names}")
    missing = [e.name for e in entries if e.needs_real and trajectories_dir is None]
    if missing:
        raise SynthesisError(
            f"entries {missing} need the shared real trajectories: pass --trajectories DIR "
            "(the folder of TUM files, e.g. ../shared/data/trajectories)"
        )
    if trajectories_dir is not None:
        needed = set().union(*(e.real_trajectories for e in entries))
        absent = sorted(n for n in needed if not (Path(trajectories_dir) / n).is_file())
        if absent:
            raise SynthesisError(f"{trajectories_dir} lacks {absent}")
    rows: dict[str, dict] = {}
    todo = []
    for e in entries:
        cfg = e.config(trajectories_dir)
        digest = config_hash(cfg)
        cached = _is_cached(out_dir / e.name, digest)
        if cached:
            rows[e.name] = {**{k: cached[k] for k in ("frames", "render_s", "fps")}, "cached": True}
        else:
            todo.append((e, cfg, digest))
    t0 = time.perf_counter()
    if todo:
        import multiprocessing as mp

        with mp.Manager() as manager:
            queue = manager.Queue()
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(max_workers=max(1, min(jobs, len(todo))), mp_context=ctx) as pool:
                futures = {pool.submit(_render_entry, e, cfg, out_dir / e.name, d, queue): e for e, cfg, d in todo}
                pending = set(futures)
                while pending:
                    while not queue.empty():
                        name, done, total = queue.get()
                        if on_progress:
                            on_progress(name, done, total)
                    finished = {f for f in pending if f.done()}
                    for f in finished:
                        rows[futures[f].name] = {**f.result(), "cached": False}
                    pending -= finished
                    time.sleep(0.1)
                while not queue.empty():
                    name, done, total = queue.get()
                    if on_progress:
                        on_progress(name, done, total)
    manifest = {
        "generator": "arcoord dataset suite",
        "wall_s": round(time.perf_counter() - t0, 1),
        "sequences": [
            {
                "name": e.name,
                "split": e.split,
                "devices": len(e.devices),
                "stress": e.stress,
                "path": e.name,
                **rows[e.name],
            }
            for e in entries
        ],
    }
    (out_dir / "suite.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return manifest


def read_split(suite_dir: Path) -> dict[str, list[str]]:
    """Names of the suite's sequences by split ({"train": [...], "test": [...]}) from its manifest."""
    f = Path(suite_dir) / "suite.yaml"
    if not f.is_file():
        raise SynthesisError(f"{suite_dir} holds no suite.yaml: render it with `arcoord dataset suite`")
    doc = yaml.safe_load(f.read_text())
    split: dict[str, list[str]] = {"train": [], "test": []}
    for s in doc["sequences"]:
        split.setdefault(s["split"], []).append(s["name"])
    return split
