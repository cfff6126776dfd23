"""``arcoord bench accuracy``: every engine on every sequence through the real path, scored against ground truth.

The path is the live one: the local stack (in-process Zenoh router and orchestrator, the gateway, and
per device its decoder, engines and selector as processes of their own), a simulated device that
H.264-encodes each frame at the given bitrate and sends it over UDP with its IMU. The benchmark listens
to the engines' poses on the bus (``engine_poses``), so every engine is scored, not only the selected one.

* ``lockstep``: after each frame the device waits until every engine answered it (or ``--frame-timeout``
  passed), so no engine drops a frame; accuracy targets hold here.
* ``realtime``: frames go out at the camera rate and the engines drop what they cannot keep up with,
  as in the live stack.

Scores come from ``arcoord.common.accuracy`` (per epoch SE3 alignment of the metric frames, Sim3 beside
it, and the per-window oracle).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from arcoord.cli import reporting
from arcoord.cli.live import SELECTOR_MODEL_HELP
from arcoord.common.errors import ArcoordError

log = logging.getLogger(__name__)

SPACE = "accuracy"
DEFAULT_ENGINES = "orbslam3-mono,orbslam3-mono-inertial,vio"


def add_parser(sub) -> None:
    p = sub.add_parser("accuracy", help="each engine on each sequence through the real path: ATE, RPE, jumps, oracle")
    p.add_argument("--dataset", type=Path, required=True, help="a suite (with suite.yaml) or one EuRoC sequence")
    p.add_argument("--sequences", default="", help="comma-separated suite entries (default: all)")
    p.add_argument("--engines", default=DEFAULT_ENGINES, help="comma-separated engine presets")
    p.add_argument("--bitrate", type=float, nargs="+", default=[3.5], help="H.264 bitrate(s), Mbit/s")
    p.add_argument("--mode", nargs="+", choices=["lockstep", "realtime"], default=["lockstep"])
    p.add_argument("--max-frames", type=int, default=0, help="frames per sequence (0: all)")
    p.add_argument("--frame-timeout", type=float, default=3.0, help="lockstep: seconds to wait for every engine")
    p.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    p.add_argument("--selector-model", default="shipped", help=SELECTOR_MODEL_HELP)
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plots", type=Path, default=None, help="directory for PNG plots (default: beside the JSON)")
    p.add_argument(
        "--rescore",
        type=Path,
        default=None,
        metavar="REPORT",
        help="run nothing: score REPORT's saved runs again with this version's scoring, into --json",
    )
    p.set_defaults(func=run_accuracy)


def dataset_sequences(dataset: Path, names: str = "") -> list[tuple[str, Path, str]]:
    """(name, EuRoC folder, split) of a suite's entries (a multi-device entry: its first device), or of one folder."""
    import yaml

    manifest = dataset / "suite.yaml"
    if not manifest.is_file():
        if not (dataset / "mav0").is_dir():
            raise ArcoordError(f"{dataset} is neither a suite (suite.yaml) nor a EuRoC sequence (mav0/)")
        return [(dataset.name, dataset, "")]
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    entries = yaml.safe_load(manifest.read_text())["sequences"]
    known = [e["name"] for e in entries]
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise ArcoordError(f"{dataset}: no suite entries {', '.join(unknown)} (known: {', '.join(known)})")
    out = []
    for entry in entries:
        if wanted and entry["name"] not in wanted:
            continue
        folder = dataset / entry["path"]
        if not (folder / "mav0").is_dir():
            folder = folder / "dev0"  # a multi-device scene: its first device
        out.append((entry["name"], folder, entry.get("split", "")))
    return out


class PoseCollector:
    """Every engine's EnginePose and the selector's SelectedPose of one device from the bus, by frame.

    ``wait_frame`` (lockstep) waits for every engine and the selector.
    """

    def __init__(self, session, space: str, device: str, engines: list[str]):
        from arcoord.common import keys

        self.engines = list(engines)
        self.poses: dict[str, dict[int, object]] = {e: {} for e in engines}
        self.selected: dict[int, object] = {}
        self._cond = threading.Condition()
        self._subscribers = [
            session.declare_subscriber(keys.engine_poses(space, device), self._on_pose),
            session.declare_subscriber(keys.selected_pose(space, device), self._on_selected),
        ]

    def _on_pose(self, sample) -> None:
        from arcoord.common.pb import bus_pb2

        pose = bus_pb2.EnginePose.FromString(sample.payload.to_bytes())
        with self._cond:
            if pose.engine in self.poses:
                self.poses[pose.engine][int(pose.header.frame_seq)] = pose
                self._cond.notify_all()

    def _on_selected(self, sample) -> None:
        from arcoord.common.pb import bus_pb2

        pose = bus_pb2.SelectedPose.FromString(sample.payload.to_bytes())
        with self._cond:
            self.selected[int(pose.header.frame_seq)] = pose
            self._cond.notify_all()

    def valid_poses(self, engine: str) -> int:
        """How many valid poses ``engine`` published so far."""
        with self._cond:
            return sum(1 for p in self.poses[engine].values() if p.pose_valid)

    def wait_frame(self, frame_seq: int, timeout_s: float) -> bool:
        """Wait until every engine answered ``frame_seq`` (True) or ``timeout_s`` passed (False)."""
        with self._cond:
            return self._cond.wait_for(
                lambda: frame_seq in self.selected and all(frame_seq in p for p in self.poses.values()), timeout_s
            )

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def engine_run(engine: str, poses: dict, stamps_ns: np.ndarray):
    """The ``EngineRun`` of one engine from its poses by frame_seq (frame i has the sequence stamp ``stamps_ns[i]``)."""
    from arcoord.common.accuracy import EngineRun
    from arcoord.common.pb import bus_pb2
    from arcoord.common.poses import pose_matrix

    n = len(stamps_ns)
    valid, metric = np.zeros(n, bool), np.zeros(n, bool)
    T = np.full((n, 4, 4), np.nan)
    epochs, ms = np.full(n, -1, np.int64), np.full(n, np.nan)
    states = [""] * n
    for seq, pose in poses.items():
        if not 0 <= seq < n:
            continue
        valid[seq], metric[seq], epochs[seq] = pose.pose_valid, pose.metric, pose.map_epoch
        ms[seq] = pose.processing_ms
        states[seq] = bus_pb2.TrackingState.Name(pose.state).removeprefix("TRACKING_STATE_")
        if pose.pose_valid:
            T[seq] = pose_matrix(pose.T_local_body)
    return EngineRun(engine, np.asarray(stamps_ns, np.int64), valid, T, metric, epochs, tuple(states), ms)


def selected_run(poses: dict, stamps_ns: np.ndarray, T_body_cam: np.ndarray):
    """The selector's output as an ``EngineRun`` named ``selected``: its camera poses in the body frame.

    The output is one continuous local frame across engine switches, so it is scored as one epoch.
    """
    from arcoord.common.accuracy import EngineRun
    from arcoord.common.geometry import invert_transform
    from arcoord.common.poses import pose_matrix

    n = len(stamps_ns)
    valid, metric = np.zeros(n, bool), np.zeros(n, bool)
    T = np.full((n, 4, 4), np.nan)
    epochs = np.full(n, -1, np.int64)
    states = [""] * n
    T_cam_body = invert_transform(np.asarray(T_body_cam, float))
    for seq, pose in poses.items():
        if not 0 <= seq < n:
            continue
        valid[seq], metric[seq], epochs[seq] = pose.pose_valid, pose.metric, 0
        states[seq] = "TRACKING" if pose.pose_valid else "LOST"
        if pose.pose_valid:
            T[seq] = pose_matrix(pose.T_local_cam) @ T_cam_body
    return EngineRun("selected", np.asarray(stamps_ns, np.int64), valid, T, metric, epochs, tuple(states),
                     np.full(n, np.nan))  # fmt: skip


def selector_report(engines: dict[str, dict], selected: dict) -> dict:
    """The selected output against the best single engine of the run (lowest metric SE3 ATE), as the targets ask:
    ATE at most 0.9 x, RPE over 10 frames and the largest jump no worse."""
    scored = [(r["ate_se3_metric_m"], e) for e, r in engines.items() if r["ate_se3_metric_m"] is not None]
    if not scored or selected["ate_se3_metric_m"] is None:
        return {"best_single": None}
    best_ate, best = min(scored)
    b = engines[best]

    def ratio(x, y):
        return None if x is None or not y else float(x / y)

    return {
        "best_single": best,
        "ate_ratio": ratio(selected["ate_se3_metric_m"], best_ate),
        "rpe10_ratio": ratio(selected["rpe_10_frames"]["translation_m_rmse"], b["rpe_10_frames"]["translation_m_rmse"]),
        "jump_ratio": ratio(selected["largest_jump_m"], b["largest_jump_m"]),
    }


def run_accuracy(args: argparse.Namespace) -> int:
    if args.rescore:
        return rescore(args)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from arcoord.cli.live import selector_model_option
    from arcoord.cli.output import make_console
    from arcoord.cli.vocab import ensure_vocabulary
    from arcoord.common.accuracy import suite_oracles
    from arcoord.common.bus import client_settings, open_session
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.device.sdk.encoder import EncoderSettings
    from arcoord.device.simulator.streamer import stream_sequence
    from arcoord.engines import registry
    from arcoord.orchestrator.stack import LocalStack

    console = make_console()
    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    for e in engines:
        registry.preset(e)  # an unknown preset fails before anything starts
    model, selector = selector_model_option(args.selector_model, tuple(engines))  # so does a missing model
    if any(registry.preset(e).needs_vocabulary for e in engines):
        ensure_vocabulary(args.vocabulary, console)
    sequences = dataset_sequences(args.dataset, args.sequences)
    for noisy in ("arcoord", "httpx", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    run_dir = Path(tempfile.mkdtemp(prefix="arcoord-bench-accuracy-"))
    plots_dir = args.plots or args.json.parent / (args.json.stem + "-plots")
    report: dict = {
        "benchmark": "accuracy",
        "command": reporting.command_line("accuracy", args),
        "machine": reporting.machine(),
        "engines": engines,
        "runs": [],
    }
    runs_total = len(args.bitrate) * len(args.mode) * len(sequences)
    scored: dict[str, list] = {}  # per bitrate and mode: each sequence's ground truth and runs, for the suite oracles
    started = time.monotonic()
    report["selector"] = selector
    # Where no engine needs the vocabulary it may not exist: the space's global map then retrieves without one.
    vocabulary = args.vocabulary if args.vocabulary.is_file() else None
    with LocalStack(vocabulary=vocabulary, run_dir=run_dir / "stack", log_level="WARNING",
                    selector_model=model) as stack:  # fmt: skip
        with open_session(client_settings(stack.router)) as session:
            columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
            with Progress(*columns, console=console, transient=True) as progress:
                overall = progress.add_task("runs", total=runs_total)
                k = 0
                for mbps in args.bitrate:
                    for mode in args.mode:
                        for name, folder, split in sequences:
                            k += 1
                            seq = read_euroc(folder)
                            n = len(seq) if not args.max_frames else min(len(seq), args.max_frames)
                            device = f"run{k}"
                            task = progress.add_task(f"{name} {mode} {mbps:g} Mbit/s", total=n)
                            reply = stack.register(SPACE, device, DeviceCalibration.of_sequence(seq),
                                                   engines=",".join(engines))  # fmt: skip
                            collector = PoseCollector(session, SPACE, device, engines)
                            timeouts = [0]

                            def after_frame(frame_seq: int, collector=collector, task=task, timeouts=timeouts):
                                progress.update(task, completed=frame_seq + 1)
                                if mode == "lockstep" and not collector.wait_frame(frame_seq, args.frame_timeout):
                                    timeouts[0] += 1

                            camera = seq.camera
                            encoder = EncoderSettings(width=camera.width, height=camera.height,
                                                      rate_hz=camera.rate_hz, bitrate_bps=int(mbps * 1e6),
                                                      keyint=max(1, min(30, round(camera.rate_hz))))  # fmt: skip
                            t_run = time.monotonic()
                            stream = stream_sequence(reply, seq, max_frames=n, encoder=encoder,
                                                     after_frame=after_frame, pose_timeout_s=3.0)  # fmt: skip
                            time.sleep(0.5)  # the last poses in flight
                            collector.close()
                            stack.unregister(SPACE, device)
                            stamps = seq.frame_stamps_ns[:n]
                            gt = seq.groundtruth.trajectory
                            runs = [engine_run(e, collector.poses[e], stamps) for e in engines]
                            chosen = selected_run(collector.selected, stamps, seq.camera.T_body_cam)
                            row = {
                                "sequence": name, "split": split, "mode": mode, "bitrate_mbps": mbps,
                                "frames": n, "wall_s": round(time.monotonic() - t_run, 1),
                                "lockstep_timeouts": timeouts[0],
                                "access_unit_kbytes_mean": round(
                                    float(np.mean([f.access_unit_bytes for f in stream.frames])) / 1e3, 2
                                ),
                                **score_run(gt, runs, chosen),
                            }  # fmt: skip
                            report["runs"].append(row)
                            _save_runs(runs + [chosen], _runs_path(plots_dir, row))
                            if len(runs) > 1:
                                scored.setdefault(f"{mbps:g}mbps-{mode}", []).append((gt, runs))
                            _plot_run(gt, runs, row, plots_dir / f"{name}-{mode}-{mbps:g}mbps.png")
                            progress.remove_task(task)
                            progress.update(overall, advance=1)
                            _write(report, args.json)  # after each run, so a long benchmark can be read as it goes
    report["wall_s"] = round(time.monotonic() - started, 1)
    report["summary"] = summarise(report)
    report["suite_oracle"] = {key: suite_oracles(v) for key, v in scored.items()}
    _write(report, args.json)
    plot_contributions(report, plots_dir / "oracle.png")
    bitrate_plot = _plot_bitrates(report, plots_dir / "bitrate.png") if len(args.bitrate) > 1 else None
    print_tables(report, console)
    console.print(f"wrote {args.json} and plots in {plots_dir}" + (f" ({bitrate_plot.name})" if bitrate_plot else ""))
    return 0


def score_run(gt, runs, chosen) -> dict:
    """A run's scores: each engine's report, the selected output's and its ratios, the per-window oracle."""
    from arcoord.common.accuracy import engine_report, oracle_report, relative_oracle_report

    engine_reports = {r.engine: engine_report(gt, r) for r in runs}
    selected = engine_report(gt, chosen)
    return {
        "engines": engine_reports,
        "selected": selected,
        "selector": selector_report(engine_reports, selected),
        "oracle": oracle_report(gt, runs) if len(runs) > 1 else None,
        "relative_oracle": relative_oracle_report(gt, runs) if len(runs) > 1 else None,
    }


def _runs_path(plots_dir: Path, row: dict) -> Path:
    return plots_dir / f"{row['sequence']}-{row['mode']}-{row['bitrate_mbps']:g}mbps.npz"


def rescore(args: argparse.Namespace) -> int:
    """Score a finished benchmark's saved runs again with this version's scoring, into ``--json``.

    The runs are the engines' per-frame outputs saved beside the report (``<report>-plots/*.npz``, or in
    ``--plots``); the ground truth comes from ``--dataset``, which must hold the report's sequences.
    """
    from arcoord.cli.output import make_console
    from arcoord.common.accuracy import suite_oracles
    from arcoord.common.datasets.euroc import read_euroc

    console = make_console()
    source = args.rescore
    try:
        report = json.loads(source.read_text())
    except (OSError, ValueError) as exc:
        raise ArcoordError(f"cannot read the benchmark report {source}: {exc}") from exc
    if report.get("benchmark") != "accuracy":
        raise ArcoordError(f"{source} is not an accuracy benchmark report")
    runs_dir = args.plots or source.parent / (source.stem + "-plots")
    folders = {name: folder for name, folder, _ in dataset_sequences(args.dataset)}
    scored: dict[str, list] = {}
    for row in report["runs"]:
        if row["sequence"] not in folders:
            raise ArcoordError(f"{args.dataset} has no sequence {row['sequence']} (the report's)")
        path = _runs_path(runs_dir, row)
        if not path.is_file():
            raise ArcoordError(f"the saved runs {path} are missing: cannot rescore {source}")
        saved = _load_runs(path)
        gt = read_euroc(folders[row["sequence"]]).groundtruth.trajectory
        runs = [saved[e] for e in report["engines"]]
        row.update(score_run(gt, runs, saved["selected"]))
        if len(runs) > 1:
            scored.setdefault(f"{row['bitrate_mbps']:g}mbps-{row['mode']}", []).append((gt, runs))
    report["rescored_from"] = str(source)
    report["summary"] = summarise(report)
    report["suite_oracle"] = {key: suite_oracles(v) for key, v in scored.items()}
    _write(report, args.json)
    plot = plot_contributions(report, args.json.parent / (args.json.stem + "-oracle.png"))
    print_tables(report, console)
    console.print(f"wrote {args.json}" + (f" and {plot}" if plot else "") + f" (the runs of {source}, scored again)")
    return 0


def _load_runs(path: Path) -> dict:
    """The ``EngineRun`` of each engine saved by ``_save_runs``, by engine name."""
    from arcoord.common.accuracy import EngineRun

    with np.load(path) as saved:
        names = sorted({key.split("/")[0] for key in saved.files})
        return {
            e: EngineRun(
                e,
                saved[f"{e}/stamps_ns"],
                saved[f"{e}/valid"],
                saved[f"{e}/T_local_body"],
                saved[f"{e}/metric"],
                saved[f"{e}/epochs"],
                tuple(str(v) for v in saved[f"{e}/states"]),
                saved[f"{e}/processing_ms"],
            )  # fmt: skip
            for e in names
        }


def _save_runs(runs, path: Path) -> None:
    """Every engine's per-frame output of one run (``EngineRun`` fields, prefixed by engine), to score it again."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for run in runs:
        for field in ("stamps_ns", "valid", "T_local_body", "metric", "epochs", "processing_ms"):
            arrays[f"{run.engine}/{field}"] = getattr(run, field)
        arrays[f"{run.engine}/states"] = np.array(run.states)
    np.savez_compressed(path, **arrays)


def _write(report: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, default=float))


def summarise(report: dict) -> dict:
    """Per (bitrate, mode, engine): mean of the per-sequence figures; per (bitrate, mode): the oracle's."""
    out: dict = {}
    for row in report["runs"]:
        key = f"{row['bitrate_mbps']:g}mbps-{row['mode']}"
        group = out.setdefault(key, {"engines": {}, "oracle_ate_m": [], "best_single_ate_m": [],
                                     "oracle_on_best_m": []})  # fmt: skip
        for engine, r in row["engines"].items():
            g = group["engines"].setdefault(engine, {})
            for field in ("ate_se3_metric_m", "ate_sim3_m", "largest_jump_m", "completion_after_init",
                          "ms_per_frame_p50", "time_to_first_pose_s"):  # fmt: skip
                g.setdefault(field, []).append(r[field])
        sel = group.setdefault("selected", {"held_out": [], "all": []})
        sel["all"].append(row)
        if row.get("split") == "test":
            sel["held_out"].append(row)
        oracle = row["oracle"]
        if oracle and oracle["ate_m"] is not None and oracle["ate_on_best_frames_m"] is not None:
            group["oracle_ate_m"].append(oracle["ate_m"])
            group["best_single_ate_m"].append(oracle["best_single_ate_m"])
            group["oracle_on_best_m"].append(oracle["ate_on_best_frames_m"])
    for group in out.values():
        rows = group.pop("selected")
        group["selected"] = {which: _selected_summary(rows[which]) for which in ("held_out", "all")}
        for g in group["engines"].values():
            for field, values in list(g.items()):
                finite = [v for v in values if v is not None]
                g[field] = {"mean": float(np.mean(finite)) if finite else None, "n": len(finite), "of": len(values)}
        o, b, ob = group.pop("oracle_ate_m"), group.pop("best_single_ate_m"), group.pop("oracle_on_best_m")
        group["oracle"] = {
            "ate_m_mean": float(np.mean(o)) if o else None,
            "best_single_ate_m_mean": float(np.mean(b)) if b else None,
            "ate_on_best_frames_m_mean": float(np.mean(ob)) if ob else None,
            # the suite's figure: mean over sequences of the oracle on the best engine's frames vs that engine
            "gain_of_means": float(1 - np.mean(ob) / np.mean(b)) if ob and np.mean(b) > 0 else None,
        }
    return out


def _selected_summary(rows: list[dict]) -> dict | None:
    """Mean ATE, RPE10 and largest jump of the selected output and of each engine over ``rows`` (sequences where
    every one of them scored), and the selected output's ratios against the engine of lowest mean ATE."""
    if not rows:
        return None
    names = ["selected", *rows[0]["engines"]]

    def pick(row, name):
        return row["selected"] if name == "selected" else row["engines"][name]

    usable = [r for r in rows if all(pick(r, n)["ate_se3_metric_m"] is not None for n in names)]
    if not usable:
        return {"sequences": 0}
    means = {
        n: {
            "ate_se3_metric_m": float(np.mean([pick(r, n)["ate_se3_metric_m"] for r in usable])),
            "rpe10_m": float(np.mean([pick(r, n)["rpe_10_frames"]["translation_m_rmse"] or 0.0 for r in usable])),
            "largest_jump_m": float(np.max([pick(r, n)["largest_jump_m"] or 0.0 for r in usable])),
        }
        for n in names
    }
    best = min((means[n]["ate_se3_metric_m"], n) for n in names[1:])[1]
    sel, b = means["selected"], means[best]
    return {
        "sequences": len(usable),
        "of": len(rows),
        "means": means,
        "best_single": best,
        "ate_ratio": sel["ate_se3_metric_m"] / b["ate_se3_metric_m"] if b["ate_se3_metric_m"] else None,
        "rpe10_ratio": sel["rpe10_m"] / b["rpe10_m"] if b["rpe10_m"] else None,
        "jump_ratio": sel["largest_jump_m"] / b["largest_jump_m"] if b["largest_jump_m"] else None,
    }


def _cm(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _pct(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _num(value, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def print_tables(report: dict, console) -> None:
    from rich.table import Table

    for key, both in report.get("suite_oracle", {}).items():
        for kind, o in both.items():
            what = "ATE" if kind == "absolute" else f"error of the motion over {o['window_frames']} frames"
            unit = "frames" if kind == "absolute" else "windows"
            console.print(
                f"suite oracle ({kind}), {key}: {o['sequences']} sequences, {o['frames']} {unit}; the best single "
                f"engine, {o['best_single']}: {what} {_cm(o['best_single_ate_m'])} cm over its {unit}; the oracle on "
                f"the same {unit}: {_cm(o['ate_on_best_frames_m'])} cm (gain {_pct(o['gain'])} %)"
            )
            for engine, c in (o.get("added_by") or {}).items():
                console.print(
                    f"  {engine} adds {_pct(c['gain'])} %: the oracle of all {_cm(c['oracle_m'])} cm, of the others "
                    f"alone {_cm(c['others_oracle_m'])} cm; it beats the others' oracle in {_pct(c['won_share'])} % "
                    f"of {c['entries']} {unit}; on the {c['entries_it_scored']} it scored it adds "
                    f"{_pct(c['gain_where_it_scored'])} %; {_pct(c.get('others_unscored_share'))} % of the others' "
                    f"squared error lies in the {c['entries'] - c['entries_it_scored']} it did not score"
                )

    for key, group in report.get("summary", {}).items():
        held = (group.get("selected") or {}).get("held_out") or (group.get("selected") or {}).get("all")
        if held and held.get("sequences"):
            m = held["means"]
            console.print(
                f"selector ({report.get('selector', 'forwarding')}), {key}, {held['sequences']} sequence(s): "
                f"ATE {_cm(m['selected']['ate_se3_metric_m'])} cm against {held['best_single']}'s "
                f"{_cm(m[held['best_single']]['ate_se3_metric_m'])} (x{_num(held['ate_ratio'], 2)}), "
                f"RPE10 x{_num(held['rpe10_ratio'], 2)}, largest jump x{_num(held['jump_ratio'], 2)}"
            )

    for row in report["runs"]:
        table = Table(title=f"{row['sequence']} ({row['split']}) {row['mode']} {row['bitrate_mbps']:g} Mbit/s")
        for col in ("engine", "ATE se3 cm", "ATE sim3 cm", "scale err %", "RPE10 cm/deg", "jump cm", "compl %",
                    "first s", "metric s", "ms p50/p95", "epochs"):  # fmt: skip
            table.add_column(col)
        rows = list(row["engines"].items()) + ([("selected", row["selected"])] if "selected" in row else [])
        for engine, r in rows:
            rpe = r["rpe_10_frames"]
            table.add_row(
                engine, _cm(r["ate_se3_metric_m"]), _cm(r["ate_sim3_m"]), _cm(r["scale_error"]),
                f"{_cm(rpe['translation_m_rmse'])}/{_num(rpe['rotation_deg_rmse'], 2)}",
                _cm(r["largest_jump_m"]),
                "-" if r["completion_after_init"] is None else f"{100 * r['completion_after_init']:.1f}",
                _num(r["time_to_first_pose_s"], 2), _num(r["time_to_metric_s"], 2),
                f"{_num(r['ms_per_frame_p50'])}/{_num(r['ms_per_frame_p95'])}",
                str(r["epochs"]),
            )  # fmt: skip
        oracle = row["oracle"]
        if oracle and oracle["ate_m"] is not None:
            gain = f"gain {100 * (oracle['gain'] or 0):.0f}% vs {oracle['best_single']}"
            share = f"{100 * oracle['scored_share']:.1f}"
            table.add_row("oracle", _cm(oracle["ate_m"]), "", "", "", "", share, "", "", "", gain)
        rel = row.get("relative_oracle")
        if rel and rel["error_m"] is not None:
            gain = f"gain {100 * (rel['gain'] or 0):.0f}% vs {rel['best_single']}"
            share = f"{100 * rel['scored_share']:.1f}"
            table.add_row("oracle (motion)", "", "", "", _cm(rel["error_m"]), "", share, "", "", "", gain)
        console.print(table)


def plot_contributions(report: dict, path: Path) -> Path | None:
    """Per engine, what it adds to the suite's absolute and relative oracles (gain overall, on the entries it
    scored, the share it wins, and the share of the others' error in entries it did not score), one row of panels
    per bitrate and mode."""
    groups = {k: v for k, v in report.get("suite_oracle", {}).items() if any("added_by" in o for o in v.values())}
    if not groups:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(len(groups), 2, figsize=(12, 4.2 * len(groups)), squeeze=False)
    for (key, both), row in zip(groups.items(), axes):
        for ax, kind in zip(row, ("absolute", "relative")):
            added = both[kind].get("added_by", {})
            engines = list(added)
            x = np.arange(len(engines))
            bars = (("gain", "oracle gain"), ("gain_where_it_scored", "where it scored"), ("won_share", "share won"),
                    ("others_unscored_share", "others' error it did not score"))  # fmt: skip
            for k, (field, label) in enumerate(bars):
                values = [100 * (added[e].get(field) or 0.0) for e in engines]
                ax.bar(x + (k - 1.5) * 0.2, values, 0.2, label=label)
            ax.axhline(10, color="k", lw=0.8, ls="--")
            ax.set_xticks(x, engines, fontsize=8)
            ax.set_ylabel("%")
            unit = "per frame (ATE)" if kind == "absolute" else f"{both[kind]['window_frames']}-frame motion"
            ax.set_title(f"{key}: what each engine adds to the {kind} oracle, {unit}", fontsize=9)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_run(gt, runs, row: dict, path: Path) -> Path:
    """Top view of each engine's metric epochs (SE3-aligned per epoch) over the ground truth, and error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arcoord.common.accuracy import aligned_errors

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (top, err) = plt.subplots(1, 2, figsize=(13, 5.5))
    t0 = runs[0].stamps_ns[0] if runs else 0
    if runs:
        span = (gt.stamps_ns >= runs[0].stamps_ns[0]) & (gt.stamps_ns <= runs[0].stamps_ns[-1])
        gt = gt.select(span)
    top.plot(gt.positions_m[:, 0], gt.positions_m[:, 1], "k-", lw=2, alpha=0.4, label="ground truth")
    for i, run in enumerate(runs):
        color = f"C{i}"
        r = row["engines"][run.engine]
        metric = bool(np.any(run.valid & run.metric))  # a scale-free engine is shown Sim3-aligned, dashed
        frames, method = (run.valid & run.metric, "se3") if metric else (run.valid, "sim3")
        errors, details = aligned_errors(gt, run, frames, method)
        style = "-" if metric else "--"
        for j, d in enumerate(details.values()):
            p = d["est"].positions_m
            top.plot(p[:, 0], p[:, 1], style, color=color, lw=1, label=f"{run.engine} ({method})" if j == 0 else None)
        ate = r["ate_se3_metric_m"] if metric else r["ate_sim3_m"]
        err.plot((run.stamps_ns - t0) / 1e9, 100 * errors, style, color=color, lw=1,
                 label=f"{run.engine}: ATE {method} {_cm(ate)} cm, {r['epochs']} epoch(s)")  # fmt: skip
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.legend(fontsize=8)
    top.set_title(f"{row['sequence']}: poses aligned per epoch (metric: SE3)")
    err.set_xlabel("time (s)")
    err.set_ylabel("translation error (cm)")
    err.set_yscale("log")
    err.legend(fontsize=8)
    err.set_title(f"{row['mode']}, {row['bitrate_mbps']:g} Mbit/s H.264")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_bitrates(report: dict, path: Path) -> Path:
    """Mean metric ATE per engine (and the oracle) against the bitrate, one line per mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = report["summary"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for mode in sorted({row["mode"] for row in report["runs"]}):
        keys = sorted((k for k in summary if k.endswith(mode)), key=lambda k: float(k.split("mbps")[0]))
        rates = [float(k.split("mbps")[0]) for k in keys]
        for i, engine in enumerate(report["engines"]):
            values = [summary[k]["engines"].get(engine, {}).get("ate_se3_metric_m", {}).get("mean") for k in keys]
            ax.plot(rates, [np.nan if v is None else 100 * v for v in values], "o-", color=f"C{i}",
                    label=f"{engine} ({mode})", ls="-" if mode == "lockstep" else "--")  # fmt: skip
        oracle = [summary[k]["oracle"]["ate_m_mean"] for k in keys]
        ax.plot(rates, [np.nan if v is None else 100 * v for v in oracle], "k^-", label=f"oracle ({mode})")
    ax.set_xlabel("H.264 bitrate (Mbit/s)")
    ax.set_ylabel("mean metric ATE (cm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
