"""``arcoord dataset``: render synthetic EuRoC sequences (``synth``), the suites (``suite``), and record which
surfaces an existing render's frames see (``surfaces``)."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from arcoord.common.errors import SynthesisError


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("dataset", help="synthetic camera + IMU datasets with exact ground truth")
    sub = parser.add_subparsers(dest="dataset_command", required=True)

    synth = sub.add_parser("synth", help="render one sequence or a multi-device scene as EuRoC folders")
    synth.add_argument("--trajectory", default="walk", help="arc, house, walk, or a TUM file (t tx ty tz qx qy qz qw)")
    synth.add_argument("--devices", type=int, default=1, help="devices in one world (one EuRoC folder each)")
    synth.add_argument("--seconds", type=float, default=20.0)
    synth.add_argument("--start", type=float, default=0.0, help="start offset into a TUM trajectory, s")
    synth.add_argument("--stagger", type=float, default=None, help="TUM: offset between devices' windows, s")
    synth.add_argument("--delay", type=float, default=2.0, help="start-time offset between devices, s")
    synth.add_argument(
        "--spread",
        type=float,
        default=0.0,
        help="devices' paths shifted this far apart along x, m (0: the same area; more: less overlap)",
    )
    synth.add_argument("--fps", type=float, default=30.0)
    synth.add_argument("--width", type=int, default=640)
    synth.add_argument("--height", type=int, default=480)
    synth.add_argument("--hfov", type=float, default=70.0, help="horizontal field of view, degrees")
    synth.add_argument("--distortion", default="0,0,0,0", help="radial-tangential k1,k2,p1,p2")
    synth.add_argument("--blur", choices=("on", "off"), default="on", help="motion blur from exposure integration")
    synth.add_argument("--exposure-ms", type=float, default=6.0, help="initial (auto) or fixed exposure")
    synth.add_argument("--auto-exposure", choices=("on", "off"), default="on")
    synth.add_argument("--noise", choices=("on", "off"), default="on", help="sensor noise")
    synth.add_argument("--rolling-shutter-ms", type=float, default=0.0, help="readout time; 0 = global shutter")
    synth.add_argument("--lighting", choices=("steady", "stress"), default="steady", help="dimming and flicker")
    synth.add_argument("--imu-noise", choices=("on", "off"), default="on", help="ADIS16448 noise and bias walk")
    synth.add_argument(
        "--time-offset-ms", type=float, default=0.0, help="camera-IMU time shift (t_imu = t_cam + shift)"
    )
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--scene", choices=("textured", "plain"), default="textured",
                       help="the room: textured, or plain (low texture: plastered walls, concrete floor)")  # fmt: skip
    synth.add_argument("--out", required=True, type=Path)
    synth.set_defaults(func=run_synth)

    suite = sub.add_parser("suite", help="render (or reuse) the standard benchmark suite")
    suite.add_argument("--out", required=True, type=Path)
    suite.add_argument(
        "--trajectories",
        type=Path,
        default=None,
        help="folder of the shared real TUM trajectories (default: ../shared/data/trajectories if present)",
    )
    suite.add_argument("--only", nargs="*", default=None, help="render only these entries")
    suite.add_argument("--set", choices=("standard", "training", "coordination"), default="standard",
                       help="standard: the benchmark suite; training: more recordings for the selector; "
                       "coordination: multi-device scenes for the global map")  # fmt: skip
    suite.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    suite.add_argument(
        "--split",
        default=None,
        help="held-out sequences as a comma list (default: the suite's own split); the rest are for training",
    )
    suite.set_defaults(func=run_suite)

    surfaces = sub.add_parser(
        "surfaces", help="write mav0/cam0/surfaces.npz (the surface patches each frame sees) where a render lacks it"
    )
    surfaces.add_argument("scene_dir", type=Path, help="a scene (scene.yaml), one device folder (mav0/) or a suite")
    surfaces.set_defaults(func=run_surfaces)


def _config_from_args(args):
    from arcoord.device.synth.camera import PinholeCamera
    from arcoord.device.synth.imu import ImuNoise
    from arcoord.device.synth.photometric import Photometry
    from arcoord.device.synth.sequence import DeviceSpec, SynthConfig
    from arcoord.device.synth.suite import _STRESS

    try:
        k = tuple(float(x) for x in args.distortion.split(","))
    except ValueError:
        k = ()
    if len(k) != 4:
        raise SynthesisError(f"--distortion wants four numbers k1,k2,p1,p2, got {args.distortion!r}")
    camera = PinholeCamera.from_fov(args.width, args.height, args.hfov, distortion=k)
    photometry = Photometry(
        motion_blur=args.blur == "on",
        exposure_s=args.exposure_ms / 1000.0,
        auto_exposure=args.auto_exposure == "on",
        noise=args.noise == "on",
        rolling_shutter_s=args.rolling_shutter_ms / 1000.0,
        lighting=_STRESS.lighting if args.lighting == "stress" else (),
    )
    if args.devices < 1:
        raise SynthesisError("--devices must be at least 1")
    is_file = args.trajectory not in ("arc", "house", "walk")
    if is_file and not Path(args.trajectory).is_file():
        raise SynthesisError(f"--trajectory: no such built-in or file: {args.trajectory}")
    stagger = args.stagger if args.stagger is not None else args.seconds / 3.0
    devices = []
    for i in range(args.devices):
        devices.append(
            DeviceSpec(
                name=f"dev{i}",
                trajectory=args.trajectory,
                seconds=args.seconds,
                start_s=args.start + (i * stagger if is_file else 0.0),
                delay_s=i * args.delay,
                seed=args.seed + i,
                timeshift_cam_imu_s=args.time_offset_ms / 1000.0,
                offset_m=(i * args.spread, 0.0, 0.0),
            )
        )
    imu_noise = ImuNoise() if args.imu_noise == "on" else ImuNoise.none()
    return SynthConfig(
        devices=tuple(devices),
        fps=args.fps,
        camera=camera,
        photometry=photometry,
        imu_noise=imu_noise,
        scene_seed=args.seed,
        scene_style=args.scene,
    )


def run_synth(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from arcoord.device.synth.sequence import synthesize

    config = _config_from_args(args)
    t0 = time.perf_counter()
    with Progress(
        "[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()
    ) as bar:
        task = bar.add_task(f"rendering {args.trajectory}", total=None)

        def progress(done, total):
            bar.update(task, completed=done, total=total)

        results = synthesize(config, args.out, progress=progress)
    seconds = time.perf_counter() - t0
    frames = sum(r.frames for r in results)
    print(
        f"wrote {frames} frames of {len(results)} device(s) to {args.out} in {seconds:.1f} s "
        f"({frames / seconds:.1f} frames/s at {config.camera.width}x{config.camera.height})"
    )
    return 0


def run_suite(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from arcoord.device.synth import suite as suite_mod

    trajectories = args.trajectories
    if trajectories is None:
        guess = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "trajectories"
        trajectories = guess.resolve() if guess.is_dir() else None
    held_out = {s.strip() for s in args.split.split(",") if s.strip()} if args.split else None
    tasks: dict[str, int] = {}
    with Progress(
        "[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()
    ) as bar:

        def on_progress(name, done, total):
            if name not in tasks:
                tasks[name] = bar.add_task(name, total=total)
            bar.update(tasks[name], completed=done, total=total)

        manifest = suite_mod.render_suite(
            args.out, trajectories, only=args.only, jobs=args.jobs, on_progress=on_progress, held_out=held_out,
            suite=suite_mod.SUITES[args.set],
        )  # fmt: skip
    total = sum(s["frames"] for s in manifest["sequences"])
    for s in manifest["sequences"]:
        state = "cached" if s["cached"] else f"{s['render_s']} s, {s['fps']} frames/s"
        print(f"{s['name']:8s} {s['split']:5s} {s['devices']} dev {s['frames']:5d} frames  {state}  ({s['stress']})")
    print(f"suite: {len(manifest['sequences'])} entries, {total} frames, {manifest['wall_s']} s wall, in {args.out}")
    return 0


def run_surfaces(args: argparse.Namespace) -> int:
    import yaml
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from arcoord.device.synth.visibility import ensure_surfaces

    root = args.scene_dir
    if (root / "suite.yaml").is_file():
        scenes = [root / s["path"] for s in yaml.safe_load((root / "suite.yaml").read_text())["sequences"]]
    else:
        scenes = [root]
    t0 = time.perf_counter()
    written = []
    with Progress(
        "[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()
    ) as bar:
        for scene in scenes:
            task = bar.add_task(f"surfaces of {scene.name}", total=None)

            def progress(done, total, task=task):
                bar.update(task, completed=done, total=total)

            written += ensure_surfaces(scene, progress=progress)
    seconds = time.perf_counter() - t0
    where = f"{len(scenes)} scenes of {root}" if len(scenes) > 1 else str(root)
    if written:
        print(f"wrote {len(written)} surfaces record(s) in {where} in {seconds:.1f} s; other devices had theirs")
    else:
        print(f"every device in {where} already has its surfaces record")
    return 0
