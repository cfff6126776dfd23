"""``arcoord bench pool``: register-to-first-pose on the local stack, with and without the warm pool.

For each mode (``cold``: every service of a device starts when it registers; ``warm``: ``--pool`` idle processes
of each service of the preset and of a global map wait, warmed, and are assigned their device or space over gRPC),
one local stack runs and ``--devices`` devices register one after another, each through the SDK as an app would
(``POST /v1/devices``, then its status polled until its services serve), then stream a rendered walk for
``--seconds`` and leave. Two scenarios: ``join``, into a space that exists, and ``new``, each into a space of its
own that its registration creates (its global map starts first; the space is deleted after). Measured per device on
this host's monotonic clock: registration to services serving, to the first pose back on the device, and to the
first valid pose. In warm mode each registration waits for the pool to be full again first (devices arriving
seconds apart: the pool's steady state). JSON, and a PNG beside it.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from arcoord.cli import reporting
from arcoord.common.errors import ArcoordError

SPACE = "bench"
POOL_FULL_TIMEOUT_S = 120.0
MODES = ("cold", "warm")
SCENARIOS = ("join", "new")
KEYS = (("register_to_serving_s", "serving"), ("register_to_first_pose_s", "first pose"),
        ("register_to_first_valid_pose_s", "first valid pose"))  # fmt: skip


def add_parser(sub) -> None:
    p = sub.add_parser("pool", help="register-to-first-pose on the local stack with and without the warm pool")
    p.add_argument("--devices", type=int, default=4, help="devices registered one after another, per mode")
    p.add_argument("--pool", type=int, default=1, help="idle processes of each service in warm mode")
    p.add_argument("--engines", default="orbslam3-mono-inertial", help="engine preset of every device")
    p.add_argument("--seconds", type=float, default=8.0, help="how long each device streams")
    p.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    p.add_argument("--cache", type=Path, default=Path("data/sequences"), help="rendered walks (reused)")
    p.add_argument("--out", type=Path, default=None, help="the stacks' run folders (default: beside the JSON)")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None, help="PNG (default: beside the JSON)")
    p.set_defaults(func=run_pool_bench)


def first_pose_times(frames, registered_ns: int) -> tuple[float | None, float | None]:
    """Seconds from ``registered_ns`` to the first pose back, and to the first valid one (None: none came)."""
    arrivals = [(f.pose_arrival_ns, f.pose.pose_valid) for f in frames if f.pose is not None]
    first = min((t for t, _ in arrivals), default=None)
    first_valid = min((t for t, valid in arrivals if valid), default=None)
    return tuple(None if t is None else (t - registered_ns) / 1e9 for t in (first, first_valid))


def _device_run(stack, space: str, name: str, sequence, calibration, engines: str, seconds: float) -> dict:
    from arcoord.device.sdk.client import register
    from arcoord.device.simulator.streamer import stream_sequence

    t0_ns = time.monotonic_ns()
    reply = register(stack.api_url, space, name, calibration, engines=engines, admin_token=stack.admin_token)
    serving_s = (time.monotonic_ns() - t0_ns) / 1e9
    frames = max(1, round(seconds * sequence.camera.rate_hz))
    result = stream_sequence(reply, sequence, max_frames=frames)
    first_s, first_valid_s = first_pose_times(result.frames, t0_ns)
    stack.unregister(space, name)
    return {"space": space, "device": name, "register_to_serving_s": round(serving_s, 3),
            "register_to_first_pose_s": None if first_s is None else round(first_s, 3),
            "register_to_first_valid_pose_s": None if first_valid_s is None else round(first_valid_s, 3),
            "frames_sent": result.frames_sent, "poses_received": result.poses_received,
            "pids": {s["name"]: s["pid"] for s in reply["services"]}}  # fmt: skip


def _run_mode(mode: str, args, sequence, calibration, run_dir: Path) -> dict:
    from arcoord.orchestrator.stack import LocalStack

    pool = args.pool if mode == "warm" else 0
    runs: dict[str, list[dict]] = {scenario: [] for scenario in SCENARIOS}
    with LocalStack(vocabulary=args.vocabulary, run_dir=run_dir, log_level="WARNING", warm_pool=pool) as stack, \
            stack.client() as client:  # fmt: skip
        response = client.post("/v1/spaces", json={"space": SPACE})
        if response.status_code != 201:
            raise ArcoordError(f"creating space {SPACE}: HTTP {response.status_code}: {response.text}")
        backend = stack.orchestrator.backend
        for scenario in SCENARIOS:
            for n in range(args.devices):
                if pool:
                    waited = time.monotonic()
                    if not backend.pool.wait_warm(POOL_FULL_TIMEOUT_S):
                        raise ArcoordError(f"the warm pool was not full within {POOL_FULL_TIMEOUT_S:.0f} s: "
                                           f"{backend.pool.counts()}")  # fmt: skip
                    waited_s = time.monotonic() - waited
                else:
                    time.sleep(1.0)  # the previous device's processes gone, as in warm mode
                    waited_s = 0.0
                space = SPACE if scenario == "join" else f"{SPACE}-new{n}"
                run = _device_run(stack, space, f"{mode}{n}", sequence, calibration, args.engines, args.seconds)
                if scenario == "new":
                    response = client.delete(f"/v1/spaces/{space}")
                    if response.status_code != 204:
                        raise ArcoordError(f"deleting space {space}: HTTP {response.status_code}: {response.text}")
                run["waited_for_pool_s"] = round(waited_s, 2)
                runs[scenario].append(run)
                print(f"  {mode} {scenario} {n + 1}/{args.devices}: serving {run['register_to_serving_s']:.2f} s, "
                      f"first pose {_s(run['register_to_first_pose_s'])}, first valid "
                      f"{_s(run['register_to_first_valid_pose_s'])}", flush=True)  # fmt: skip
    return {"pool": pool, "scenarios": {scenario: {"devices": devices, "summary": _summary(devices)}
                                        for scenario, devices in runs.items()}}  # fmt: skip


def _s(value: float | None) -> str:
    return "none" if value is None else f"{value:.2f} s"


def _summary(devices: list[dict]) -> dict:
    out = {}
    for key, _label in KEYS:
        values = np.array([d[key] for d in devices if d[key] is not None], float)
        out[key] = ({"p50": round(float(np.median(values)), 3), "min": round(float(values.min()), 3),
                     "max": round(float(values.max()), 3), "n": int(values.size)} if values.size else
                    {"p50": None, "min": None, "max": None, "n": 0})  # fmt: skip
    return out


def run_pool_bench(args: argparse.Namespace) -> int:
    from arcoord.cli.live import ensure_sequences
    from arcoord.cli.output import make_console
    from arcoord.cli.vocab import ensure_vocabulary
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.datasets.euroc import read_euroc

    if args.devices < 1 or args.pool < 1:
        raise ArcoordError("--devices and --pool must be at least 1")
    console = make_console()
    for noisy in ("arcoord", "httpx", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    ensure_vocabulary(args.vocabulary, console)
    [path] = ensure_sequences(1, 20.0, args.cache, console)  # the demo's first walk: rendered once, reused
    sequence = read_euroc(path)
    calibration = DeviceCalibration.of_sequence(sequence)
    out = args.out or args.json.with_suffix("")
    modes = {}
    for mode in MODES:
        print(f"{mode}: {args.devices} devices, {args.engines}" + (f", pool of {args.pool}" if mode == "warm" else ""))
        modes[mode] = _run_mode(mode, args, sequence, calibration, out / mode)
    saved = {}
    for scenario in SCENARIOS:
        cold, warm = (modes[m]["scenarios"][scenario]["summary"] for m in MODES)
        saved[scenario] = {key: None if cold[key]["p50"] is None or warm[key]["p50"] is None else
                           round(cold[key]["p50"] - warm[key]["p50"], 3) for key in cold}  # fmt: skip
    result = {
        "command": reporting.command_line("pool", args),
        "machine": reporting.machine(),
        "what": "register (SDK: POST /v1/devices, status polled) to serving, to the first pose back and to the first "
                "valid pose, one device after another; join: into an existing space, new: into a space of its own "
                "that the registration creates; warm: the pool full before each registration",
        "engines": args.engines,
        "sequence": path.name,
        "modes": modes,
        "saved_p50_s": saved,
    }  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    plot = args.plot or args.json.with_suffix(".png")
    _plot(modes, plot, args.engines)
    for scenario in SCENARIOS:
        cold, warm = (modes[m]["scenarios"][scenario]["summary"] for m in MODES)
        for key, label in KEYS:
            print(f"{scenario}: register to {label}: cold p50 {_s(cold[key]['p50'])}, warm p50 {_s(warm[key]['p50'])}")
    print(f"wrote {args.json} and {plot}")
    return 0


def _plot(modes: dict, path: Path, engines: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SCENARIOS), figsize=(10, 3.8), sharey=True)
    width = 0.38
    for ax, scenario in zip(axes, SCENARIOS):
        for k, mode in enumerate(MODES):
            result = modes[mode]["scenarios"][scenario]
            for j, (key, _label) in enumerate(KEYS):
                values = [d[key] for d in result["devices"] if d[key] is not None]
                x = j + (k - 0.5) * width
                ax.scatter(np.full(len(values), x), values, s=14, color=f"C{k}", zorder=3)
                p50 = result["summary"][key]["p50"]
                if p50 is not None:
                    ax.bar(x, p50, width * 0.9, color=f"C{k}", alpha=0.35, label=mode if j == 0 else None)
        ax.set_xticks(range(len(KEYS)), [label for _, label in KEYS])
        ax.set_title({"join": "joining a space", "new": "first device of a new space"}[scenario])
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("seconds from registration")
    axes[0].legend()
    fig.suptitle(f"warm pool vs cold start, {engines} (bars: medians, dots: devices)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
