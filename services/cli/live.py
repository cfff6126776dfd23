"""Run the local real-time stack with simulated devices and measure it: what ``arcoord demo`` and
``arcoord bench latency`` share.

The stack is the one ``arcoord up`` starts (in-process Zenoh router and orchestrator API, the gateway
as a child process); each registered device gets its decoder, engine(s) and selector as processes of
their own, and each simulated device streams from a process of its own too (as a phone would be), so
every service's CPU time is its own. Latency stages come from the trace of every returned pose
(``arcoord.common.stages``); accuracy from the returned trajectory against the sequence's ground truth.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import queue as queue_module
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arcoord.cli import reporting
from arcoord.common.errors import ArcoordError

log = logging.getLogger(__name__)

DEVICE_NICE = -5  # simulated phones run at this priority (where allowed): see _stream_child
DISPLAY_BUDGET_MS = 100.0  # three frames at 30 FPS: the paper's handheld display budget
TARGETS = {"end_to_end_p50_ms": 40.0, "within_100ms_share": 0.99, "bus_hop_p50_ms": 1.0, "dropped_share": 0.05}


def selector_model_option(value: str, engines: tuple[str, ...]) -> tuple[str, str]:
    """A benchmark's ``--selector-model`` over ``engines``: (ARCOORD_SELECTOR_MODEL for the stack, its label).

    ``shipped``: the shipped model over the engines, forwarding where none reads them; ``none``: forwarding;
    otherwise a model file or directory, made absolute: one that does not exist is a clear ``ArcoordError``."""
    from arcoord.selector.settings import SHIPPED_MODELS

    if value in ("", "none"):
        return "", "forwarding"
    if value == SHIPPED_MODELS:
        from arcoord.selector.model import find_shipped_model

        try:
            model, _ = find_shipped_model(engines)
        except ArcoordError:
            return "", f"forwarding: no shipped model reads {'+'.join(engines)}"
        return SHIPPED_MODELS, f"learned, shipped model over {'+'.join(model.engines)}"
    path = Path(value)
    if not path.exists():
        raise ArcoordError(f"--selector-model: no such model {path} (make one: arcoord selector train)")
    return str(path.resolve()), f"learned {path}"


SELECTOR_MODEL_HELP = (
    "the learned selector's model: shipped (the default: the shipped one over the engines, forwarding where none "
    "reads them), a model file or directory, or none (forwarding)"
)


@dataclass(frozen=True)
class DeviceRun:
    """One simulated device: its sequence and its clock's simulated error."""

    name: str
    sequence: Path
    clock_offset_ms: float = 0.0
    clock_drift_ppm: float = 0.0


def ensure_sequences(count: int, seconds: float, cache_dir: Path, console, blur: bool = True) -> list[Path]:
    """``count`` handheld walks of ``seconds`` (different paths and rooms), rendered once into ``cache_dir``."""
    from arcoord.device.synth.photometric import Photometry
    from arcoord.device.synth.sequence import DeviceSpec, SynthConfig
    from arcoord.device.synth.suite import config_hash

    paths = []
    for i in range(count):
        config = SynthConfig(
            devices=(DeviceSpec(trajectory="walk", seconds=seconds, seed=11 + i),),
            photometry=Photometry(motion_blur=blur),
            scene_seed=i,
        )
        out = cache_dir / f"walk{i}-{config_hash(config)}"
        render_once(config, out, f"rendering walk {i + 1}/{count} ({seconds:.0f} s)", console)
        paths.append(out)
    return paths


def ensure_scene(devices: int, seconds: float, cache_dir: Path, console, blur: bool = True) -> Path:
    """A scene of ``devices`` handheld walks in one room (each starting 2 s after the one before), rendered once
    into ``cache_dir``: a folder per device and ``scene.yaml``, with the surfaces record."""
    from arcoord.device.synth.photometric import Photometry
    from arcoord.device.synth.sequence import DeviceSpec, SynthConfig
    from arcoord.device.synth.suite import config_hash

    config = SynthConfig(
        devices=tuple(DeviceSpec(name=f"dev{i}", trajectory="walk", seconds=seconds, seed=11 + i, delay_s=2.0 * i)
                      for i in range(devices)),  # fmt: skip
        photometry=Photometry(motion_blur=blur),
        scene_seed=8,
    )
    out = cache_dir / f"scene{devices}-{config_hash(config)}"
    render_once(config, out, f"rendering {devices} walks in one room ({seconds:.0f} s each)", console)
    return out


def render_once(config, out: Path, what: str, console) -> None:
    """Render ``config`` into ``out`` with a progress bar, unless a finished render is there (``.complete``)."""
    if (out / ".complete").is_file():
        return
    from rich.progress import Progress

    from arcoord.device.synth.sequence import synthesize

    with Progress(console=console, transient=True) as progress:
        task = progress.add_task(what, total=None)
        synthesize(config, out, progress=lambda done, total: progress.update(task, completed=done, total=total))
    (out / ".complete").write_text("ok\n")


def _stream_child(result_queue, reply: dict, sequence: str, offset_ns: int, drift_ppm: float) -> None:
    """A simulated device in its own process: stream, then hand the result back."""
    try:
        try:  # a simulated phone stands for a device with a CPU of its own: the server's load must not starve it
            os.nice(DEVICE_NICE)
        except OSError:  # not permitted (not root): it shares the CPU as it is
            pass
        from arcoord.device.sdk.client import DeviceClock
        from arcoord.device.simulator.streamer import stream_sequence

        result = stream_sequence(reply, sequence, clock=DeviceClock(offset_ns, drift_ppm))
        result_queue.put(("ok", os.getpid(), result))
    except BaseException as exc:  # the parent reports it
        result_queue.put(("error", os.getpid(), f"{type(exc).__name__}: {exc}"))


def cpu_s(pid: int) -> float | None:
    import psutil

    try:
        times = psutil.Process(pid).cpu_times()
        return times.user + times.system
    except psutil.Error:
        return None


def _evaluate(sequence_dir: Path, trajectory) -> dict:
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.common.metrics import evaluate

    if len(trajectory) < 10:
        return {"poses": len(trajectory), "error": "fewer than 10 valid poses"}
    gt = read_euroc(sequence_dir).camera_trajectory()
    sim3 = evaluate(gt, trajectory, align="sim3")
    se3 = evaluate(gt, trajectory, align="se3")
    return {
        "poses": len(trajectory),
        "ate_sim3_m": sim3["ate"]["translation_m"]["rmse"],
        "scale": sim3["alignment"]["scale"],
        "ate_se3_m": se3["ate"]["translation_m"]["rmse"],
        "coverage": sim3["completion"]["coverage"],
        "time_to_first_pose_s": sim3["completion"]["time_to_first_pose_s"],
        "largest_jump_m": sim3["largest_jump"]["translation_m"],
    }


def run_live(
    devices: list[DeviceRun],
    engines: str,
    vocabulary: Path,
    run_dir: Path,
    console,
    space: str = "bench",
    selector_model: str = "",
) -> dict:
    """Start the stack, register and stream every device at once, tear everything down; the report."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from arcoord.cli.accuracy import PoseCollector
    from arcoord.common.bus import open_session
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.common.stages import BUS_HOPS, stage_table, summarise_ms
    from arcoord.orchestrator.stack import LocalStack

    run_dir.mkdir(parents=True, exist_ok=True)
    # a report, not a log: the stack's own lines only from warnings up (its services log to run_dir)
    for noisy in ("arcoord", "httpx", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    sequences = {d.name: read_euroc(d.sequence) for d in devices}
    duration_s = max(len(s) / s.camera.rate_hz for s in sequences.values())
    context = multiprocessing.get_context("spawn")
    result_queue = context.Queue()
    started = time.monotonic()
    with (
        LocalStack(vocabulary=vocabulary, run_dir=run_dir / "stack", log_level="WARNING",
                   selector_model=selector_model) as stack,
        contextlib.ExitStack() as resources,
    ):
        console.print(
            f"stack up: Zenoh router {stack.router}, gateway (pid {stack.gateway.pid}) UDP {stack.udp_port} "
            f"and {stack.ws_url}, orchestrator API {stack.api_url}"
        )
        replies, service_pids = {}, {"gateway": stack.gateway.pid, "router+orchestrator": os.getpid()}
        bus = resources.enter_context(open_session(stack.observer_bus()))  # the engines' own poses
        collectors = {}
        for d in devices:
            reply = stack.register(space, d.name, DeviceCalibration.of_sequence(sequences[d.name]), engines=engines)
            replies[d.name] = reply
            for service in reply["services"]:
                service_pids[f"{d.name}/{service['name']}"] = service["pid"]
            device_engines = [s["name"].removeprefix("engine:") for s in reply["services"]
                              if s["name"].startswith("engine:")]  # fmt: skip
            collectors[d.name] = PoseCollector(bus, space, d.name, device_engines)
            names = ", ".join(f"{s['name']} (pid {s['pid']})" for s in reply["services"])
            console.print(f"registered {space}/{d.name}: {names}")
        with stack.client() as client:
            space_out = client.get(f"/v1/spaces/{space}").json()
        if (space_out.get("globalmap") or {}).get("pid"):
            service_pids[f"{space}/globalmap"] = space_out["globalmap"]["pid"]
        setup_s = time.monotonic() - started
        children = []
        for d in devices:
            process = context.Process(
                target=_stream_child,
                args=(
                    result_queue, replies[d.name], str(d.sequence), round(d.clock_offset_ms * 1e6), d.clock_drift_ppm
                ),
                name=f"device-{d.name}",
            )
            children.append(process)
        cpu_before = {name: cpu_s(pid) for name, pid in service_pids.items()}
        t_stream = time.monotonic()
        for process in children:
            process.start()
        results, errors, device_pids = {}, [], {}
        columns = (TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn())
        with Progress(*columns, console=console, transient=True) as progress:
            task = progress.add_task(f"streaming {len(devices)} device(s) for {duration_s:.0f} s", total=duration_s)
            while len(results) + len(errors) < len(children):
                progress.update(task, completed=min(duration_s, time.monotonic() - t_stream))
                try:
                    status, pid, payload = result_queue.get(timeout=0.2)
                except queue_module.Empty:
                    if not any(p.is_alive() for p in children) and result_queue.empty():
                        errors.append("a simulated device process died without a result")
                        break
                    continue
                if status == "ok":
                    results[payload.device] = payload
                    device_pids[payload.device] = pid
                else:
                    errors.append(payload)
        stream_s = time.monotonic() - t_stream
        cpu_after = {name: cpu_s(pid) for name, pid in service_pids.items()}
        for process in children:
            process.join(timeout=10)
        service_stats = {}
        with stack.client() as client:
            for d in devices:
                response = client.get(f"/v1/devices/{space}/{d.name}")
                if response.status_code == 200:
                    service_stats[d.name] = response.json()
        for collector in collectors.values():
            collector.close()
        for d in devices:
            stack.unregister(space, d.name)
    console.print(f"stack stopped: every service ended (logs in {run_dir})")
    if errors:
        raise ArcoordError(f"simulated device failed: {errors[0]}")

    frames_sent = sum(r.frames_sent for r in results.values())
    headers, e2e_ms, per_device = [], [], {}
    for d in devices:
        result = results[d.name]
        device_headers = [f.pose.header for f in result.frames if f.pose is not None]
        headers += device_headers
        lat = result.latencies_ms
        e2e_ms += lat.tolist()
        per_device[d.name] = {
            "frames_sent": result.frames_sent,
            "poses_received": result.poses_received,
            "valid_poses": len(result.trajectory()),
            "keyframe_requests": result.keyframe_requests,
            "end_to_end": summarise_ms(lat),
            "end_to_end_samples_ms": np.round(lat, 2).tolist(),
            "within_100ms_share": float(np.mean(lat <= DISPLAY_BUDGET_MS)) if lat.size else 0.0,
            "accuracy": _evaluate(d.sequence, result.trajectory()),
            "clock": {"offset_ms": d.clock_offset_ms, "drift_ppm": d.clock_drift_ppm},
            "engine_frames_dropped": _engine_drops(service_stats.get(d.name, {})),
            "engines": engine_reports(sequences[d.name], result, collectors[d.name]),
        }
        result.write_tum(run_dir / f"{d.name}_returned.tum")
    stages = stage_table(headers)
    e2e = summarise_ms(e2e_ms)
    poses_received = sum(r.poses_received for r in results.values())
    cpu_ms_per_frame = {}  # a device's services per frame of that device; shared services per frame of all
    for name in service_pids:
        if cpu_before.get(name) is not None and cpu_after.get(name) is not None:
            device = name.split("/", 1)[0] if "/" in name and name.split("/", 1)[0] in results else None
            frames = results[device].frames_sent if device in results else frames_sent
            cpu_ms_per_frame[name] = 1e3 * (cpu_after[name] - cpu_before[name]) / max(frames, 1)
    within = float(np.mean(np.asarray(e2e_ms) <= DISPLAY_BUDGET_MS)) if e2e_ms else 0.0  # share of the poses back
    dropped = 1.0 - poses_received / max(frames_sent, 1)
    bus_p50 = {hop: stages[hop]["p50_ms"] for hop in BUS_HOPS if hop in stages}
    report = {
        "engines": engines,
        "devices": len(devices),
        "frames_sent": frames_sent,
        "poses_received": poses_received,
        "frames_dropped_share": dropped,
        "within_100ms_share": within,
        "end_to_end": e2e,
        "stages": stages,
        "cpu_ms_per_frame": cpu_ms_per_frame,
        "per_device": per_device,
        "targets": {
            "end_to_end_p50_under_40ms": bool(e2e.get("p50_ms", np.inf) < TARGETS["end_to_end_p50_ms"]),
            "within_100ms_at_least_99pct": within >= TARGETS["within_100ms_share"],
            "bus_hops_p50_under_1ms": bool(bus_p50) and all(v < TARGETS["bus_hop_p50_ms"] for v in bus_p50.values()),
            "dropped_under_5pct": dropped < TARGETS["dropped_share"],
        },
        "timing_s": {"setup": round(setup_s, 2), "stream": round(stream_s, 2)},
        "machine": reporting.machine(),
        "device_processes_nice": DEVICE_NICE,
    }
    return report


def engine_reports(seq, result, collector) -> dict[str, dict]:
    """Each engine's own live poses (as it published them, frames it dropped included) against ground truth."""
    from arcoord.cli.accuracy import engine_run
    from arcoord.common.accuracy import engine_report

    stamps = np.array([f.sequence_stamp_ns for f in result.frames], np.int64)
    if seq.groundtruth is None or stamps.size < 2:
        return {}
    gt = seq.groundtruth.trajectory
    return {e: engine_report(gt, engine_run(e, collector.poses[e], stamps)) for e in collector.engines}


def _engine_drops(device_detail: dict) -> dict[str, float]:
    """Frames each engine skipped under load (latest-frame-wins), from its Stats."""
    out = {}
    for service in device_detail.get("services", []):
        for key, value in (service.get("stats") or {}).get("values", {}).items():
            if key.startswith("arcoord_engine_frames_dropped_total"):
                out[service["name"]] = value
    return out


def print_report(report: dict, console) -> None:
    """The stage table, the headline figures and the accuracy, as rich tables."""
    from rich.table import Table

    table = Table(title=f"latency per stage, {report['devices']} device(s), {report['engines']} (ms)")
    for column in ("stage", "p50", "p95", "p99", "n"):
        table.add_column(column, justify="left" if column == "stage" else "right")
    for name, s in report["stages"].items():
        if s.get("n"):
            table.add_row(name, f"{s['p50_ms']:.2f}", f"{s['p95_ms']:.2f}", f"{s['p99_ms']:.2f}", str(s["n"]))
    console.print(table)
    e2e = report["end_to_end"]
    console.print(
        f"end to end (capture to pose on the device): p50 {e2e.get('p50_ms', float('nan')):.1f} ms, "
        f"p95 {e2e.get('p95_ms', float('nan')):.1f} ms, p99 {e2e.get('p99_ms', float('nan')):.1f} ms; "
        f"{100 * report['within_100ms_share']:.1f} % of poses back within 100 ms; "
        f"{100 * report['frames_dropped_share']:.1f} % of frames without a pose"
    )
    cpu = ", ".join(f"{k} {v:.1f}" for k, v in report["cpu_ms_per_frame"].items())
    console.print(f"CPU ms per frame: {cpu}")
    accuracy = Table(title=f"returned trajectories against ground truth (selector: {report.get('selector', '?')})")
    for column in ("device", "poses", "ATE Sim3 (m)", "scale", "ATE SE3 (m)", "coverage"):
        accuracy.add_column(column, justify="left" if column == "device" else "right")
    for name, d in report["per_device"].items():
        a = d["accuracy"]
        if "ate_sim3_m" in a:
            accuracy.add_row(name, str(a["poses"]), f"{a['ate_sim3_m']:.3f}", f"{a['scale']:.3f}",
                             f"{a['ate_se3_m']:.3f}", f"{a['coverage']:.2f}")
        else:
            accuracy.add_row(name, str(a.get("poses", 0)), a.get("error", ""), "", "", "")
    console.print(accuracy)
    engines = Table(title="each engine's own live poses against ground truth (per epoch; metric frames SE3-aligned)")
    for column in ("device", "engine", "valid", "metric", "ATE SE3 (cm)", "ATE Sim3 (cm)", "jump (cm)",
                   "completion", "first pose (s)", "epochs", "ms p50"):  # fmt: skip
        engines.add_column(column, justify="left" if column in ("device", "engine") else "right")

    def fmt(value, scale: float = 1.0, digits: int = 1) -> str:
        return "-" if value is None else f"{scale * value:.{digits}f}"

    for name, d in report["per_device"].items():
        for engine, r in d.get("engines", {}).items():
            engines.add_row(
                name, engine, str(r["valid"]), str(r["metric"]), fmt(r["ate_se3_metric_m"], 100),
                fmt(r["ate_sim3_m"], 100), fmt(r["largest_jump_m"], 100), fmt(r["completion_after_init"], digits=2),
                fmt(r["time_to_first_pose_s"], digits=2), str(r["epochs"]), fmt(r["ms_per_frame_p50"]),
            )  # fmt: skip
    console.print(engines)


def plot_report(report: dict, path: Path) -> Path:
    """Stage p50 / p95 bars and the end-to-end latency distribution, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = {k: v for k, v in report["stages"].items() if v.get("n") and k != "end_to_end"}
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [3, 2]})
    names = list(stages)
    y = np.arange(len(names))
    ax0.barh(y, [stages[n]["p95_ms"] for n in names], color="#c6dbef", label="p95")
    ax0.barh(y, [stages[n]["p50_ms"] for n in names], color="#2171b5", label="p50")
    ax0.set_yticks(y, names)
    ax0.invert_yaxis()
    ax0.set_xlabel("ms")
    ax0.set_title("latency per stage")
    ax0.legend()
    e2e = report["end_to_end"]
    for name, device in report["per_device"].items():
        v = np.sort(np.asarray(device["end_to_end_samples_ms"]))
        if v.size:
            ax1.plot(v, np.arange(1, v.size + 1) / v.size, label=name)
    ax1.axvline(DISPLAY_BUDGET_MS, color="k", linestyle="--", linewidth=1, label="100 ms budget")
    ax1.set_xlabel("capture to pose on the device (ms)")
    ax1.set_ylabel("share of poses")
    ax1.set_title(f"end to end: p50 {e2e.get('p50_ms', 0):.1f} ms, p99 {e2e.get('p99_ms', 0):.1f} ms")
    ax1.grid(alpha=0.3)
    ax1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(report: dict, json_path: Path) -> None:
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(report, indent=2, default=float) + "\n")
