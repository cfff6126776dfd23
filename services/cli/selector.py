"""``arcoord selector train``: the learned selector's error model from the engines' offline runs;
``arcoord selector evaluate``: a trained model's held-out evaluation again.

Each engine runs offline over each sequence (in a process of its own: an ORB-SLAM3 crash costs one run,
not the command) and its per-frame answers are cached (``--cache``/<sequence>/<engine>-<code digest>.npz,
with the frames' blur beside), so a second training reuses them and a changed engine runs again.
Features and targets come from ``arcoord.selector.dataset``; sequences are split as the suite says
(``split: train`` trains, the others are held out and evaluated), one training sequence validates for
early stopping. The model goes
to ``--out`` with its schema, and a JSON report beside it: per held-out sequence and engine, the
Spearman correlation of predicted and actual RPE, and how often the engine predicted best was best.
``evaluate`` scores a model on the sequences it did not train on with this code's switcher and scoring
(the shipped models' reports, say, after the selector changed) and writes the report and plot again.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from arcoord.common.errors import ArcoordError

log = logging.getLogger(__name__)

DEFAULT_ENGINES = "vio,orbslam3-mono-inertial,direct"


def add_parser(sub) -> None:
    p = sub.add_parser("selector", help="the learned selector: train its error model, evaluate one")
    commands = p.add_subparsers(dest="selector_command", required=True)
    t = commands.add_parser("train", help="run the engines offline, build features and targets, train, evaluate")
    t.add_argument("--data", type=Path, nargs="+", default=[Path("data/suite")],
                   help="suites (suite.yaml) or EuRoC sequences; a lone sequence trains")  # fmt: skip
    t.add_argument("--engines", default=DEFAULT_ENGINES, help="comma-separated engine presets, in output order")
    t.add_argument("--out", type=Path, required=True, help="the model file to write (.pt); its report beside (.json)")
    t.add_argument("--cache", type=Path, default=Path("data/selector-cache"))
    t.add_argument("--kind", choices=("mlp", "lstm"), default="mlp")
    t.add_argument("--validation", default="", help="training sequence that validates (default: the last)")
    t.add_argument("--horizon", type=int, default=10, help="frames of the RPE target")
    t.add_argument("--max-frames", type=int, default=0, help="frames per sequence (0: all)")
    t.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    t.set_defaults(func=run_train)
    e = commands.add_parser("evaluate", help="a trained model's held-out evaluation again, its report written anew")
    e.add_argument("--model", type=Path, required=True, help="a model from `arcoord selector train` (.pt)")
    e.add_argument("--data", type=Path, nargs="+", default=[Path("data/suite")],
                   help="suites or EuRoC sequences: those the model did not train on are evaluated")  # fmt: skip
    e.add_argument("--report", type=Path, default=None, help="the report to write (default: the model's .json)")
    e.add_argument("--cache", type=Path, default=Path("data/selector-cache"))
    e.add_argument("--max-frames", type=int, default=0, help="frames per sequence (0: all)")
    e.add_argument("--vocabulary", type=Path, default=Path("data/orb_vocabulary.txt"))
    e.set_defaults(func=run_evaluate)


def engine_track(folder: str, engine: str, vocabulary: str | None, max_frames: int):
    """One engine's offline run over one sequence, as an ``EngineTrack`` (module level: runs in a child)."""
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.engines.offline import run_offline
    from arcoord.engines.registry import build_engine
    from arcoord.selector.dataset import EngineTrack

    sequence = read_euroc(folder)
    built = build_engine(engine, DeviceCalibration.of_sequence(sequence), vocabulary)
    run = run_offline(built, sequence, frames=max_frames or None)
    return EngineTrack.from_outputs(engine, run.stamps_ns, run.outputs, run.ms_per_frame)


def frame_blur(folder: Path, count: int) -> np.ndarray:
    """The decoder's blur metric of the first ``count`` frames (from the raw images: no H.264 offline)."""
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.decoder.decode import blur_laplacian_var

    sequence = read_euroc(folder)
    return np.array([blur_laplacian_var(sequence.image(i)) for i in range(count)])


def cached_tracks(name: str, folder: Path, engines: list[str], args, progress, task) -> tuple[dict, np.ndarray]:
    """Every engine's track of one sequence (run now or read from the cache) and the frames' blur."""
    from arcoord.engines import registry
    from arcoord.engines.orbslam3.offline import run_isolated
    from arcoord.selector.dataset import EngineTrack

    where = args.cache / name
    where.mkdir(parents=True, exist_ok=True)
    tracks = {}
    for engine in engines:
        path = where / f"{engine}-{registry.source_digest(engine)}-{args.max_frames or 'all'}.npz"
        if path.is_file():
            tracks[engine] = EngineTrack.load(path)
        else:
            progress.update(task, description=f"{name}: {engine}")
            vocabulary = str(args.vocabulary) if registry.preset(engine).needs_vocabulary else None
            track = run_isolated(engine_track, str(folder), engine, vocabulary, args.max_frames,
                                 log_path=where / f"{engine}.log")  # fmt: skip
            track.save(path)
            tracks[engine] = track
        progress.advance(task)
    blur_path = where / f"blur-{args.max_frames or 'all'}.npy"
    if blur_path.is_file():
        blur = np.load(blur_path)
    else:
        blur = frame_blur(folder, len(next(iter(tracks.values())).stamps_ns))
        np.save(blur_path, blur)
    return tracks, blur


def calibration_bins(predicted_m: np.ndarray, actual_m: np.ndarray, engines, bins: int = 5) -> dict[str, list]:
    """Per engine: the held-out frames in ``bins`` quantile bins of predicted error, mean predicted and actual."""
    out = {}
    for k, engine in enumerate(engines):
        known = np.isfinite(actual_m[:, k])
        p, a = predicted_m[known, k], actual_m[known, k]
        if p.size < bins:
            out[engine] = []
            continue
        edges = np.quantile(p, np.linspace(0, 1, bins + 1))
        which = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, bins - 1)
        out[engine] = [{"predicted_m": float(p[which == b].mean()), "actual_m": float(a[which == b].mean()),
                        "frames": int(np.sum(which == b))} for b in range(bins) if np.any(which == b)]  # fmt: skip
    return out


def selected_trajectories(model, held_out: dict, stack, entries) -> dict:
    """Per held-out sequence (``held_out``: its engine tracks by name): ATE / RPE10 / largest jump of the selected
    output as the service makes it (anchored), of the same without the anchor, of the fused one
    (``SwitchSettings.fuse``) and of each engine alone, and the oracle's ATE."""
    from arcoord.common.accuracy import EngineRun, engine_report, oracle_report
    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.selector.switching import EnginePoseIn, Switcher, SwitchSettings

    folders = {name: folder for name, folder, _ in entries}
    out = {}
    for name, tracks in held_out.items():
        x, _ = stack([name])
        predicted = model.predict_m(x)
        gt = read_euroc(folders[name]).groundtruth.trajectory
        stamps = next(iter(tracks.values())).stamps_ns
        runs, switches = {}, {}
        variants = (("selected", SwitchSettings()), ("unanchored", SwitchSettings(anchor=False)),
                    ("fused", SwitchSettings(fuse=True)))  # fmt: skip
        for label, settings in variants:
            switcher = Switcher(settings)
            n = len(predicted)
            T = np.full((n, 4, 4), np.nan)
            valid = np.zeros(n, bool)
            for i in range(n):
                poses = {e: EnginePoseIn(t.T_local_body[i] if t.valid[i] and t.metric[i] else None, int(t.epochs[i]),
                                         i) for e, t in tracks.items()}  # fmt: skip
                step = switcher.step(dict(zip(model.engines, predicted[i])), poses)
                if step.valid:
                    T[i], valid[i] = step.T_out_body, True
            runs[label] = EngineRun(label, stamps, valid, T, valid.copy(), np.zeros(n, np.int64),
                                    tuple("TRACKING" if v else "" for v in valid), np.zeros(n))  # fmt: skip
            switches[label] = switcher.switches
        for e, t in tracks.items():
            runs[e] = EngineRun(e, t.stamps_ns, t.valid, t.T_local_body, t.metric, t.epochs, tuple(t.states.tolist()),
                                t.processing_ms)  # fmt: skip
        rows = {}
        for label, run in runs.items():
            r = engine_report(gt, run)
            rows[label] = {"ate_m": r["ate_se3_metric_m"], "rpe10_m": r["rpe_10_frames"]["translation_m_rmse"],
                           "jump_m": r["largest_jump_m"], "scored_share": r["ate_se3_scored_share"]}  # fmt: skip
        for label, _ in variants:
            rows[label]["switches"] = switches[label]
        oracle = oracle_report(gt, [runs[e] for e in tracks])
        rows["oracle"] = {"ate_m": oracle["ate_m"], "rpe10_m": None, "jump_m": None,
                          "scored_share": oracle["scored_share"]}  # fmt: skip
        out[name] = rows
    return out


def sequence_data(entries, schema, horizon: int, args, console) -> tuple[dict, dict]:
    """Per sequence: (split, feature rows, targets) and the engines' tracks, the engines run or read from the cache."""
    from rich.progress import Progress

    from arcoord.common.datasets.euroc import read_euroc
    from arcoord.selector.dataset import sequence_rows, sequence_targets

    engines = list(schema.engines)
    per_sequence, tracks_of = {}, {}
    with Progress(console=console) as progress:
        task = progress.add_task("engine runs", total=len(entries) * len(engines))
        for name, folder, split in entries:
            tracks, blur = cached_tracks(name, folder, engines, args, progress, task)
            sequence = read_euroc(folder)
            imu = sequence.imu
            stamps = next(iter(tracks.values())).stamps_ns
            rows = sequence_rows(schema, stamps, blur, imu.stamps_ns, imu.gyro_rad_s, imu.accel_m_s2, tracks)
            targets = sequence_targets(sequence.groundtruth.trajectory, tracks, schema.engines, horizon)
            per_sequence[name] = (split, rows, targets)
            tracks_of[name] = tracks
    return per_sequence, tracks_of


def stacked(per_sequence: dict, names, settings) -> tuple[np.ndarray, np.ndarray]:
    """The rows (an LSTM's: sequences of them) and targets of ``names``, one after the other."""
    from arcoord.selector.model import sequences

    xs, ys = [], []
    for n in names:
        _, rows, targets = per_sequence[n]
        if settings.kind == "lstm":
            starts = np.zeros(len(rows), bool)
            starts[0] = True
            rows = sequences(rows, settings.sequence_frames, starts)
        xs.append(rows)
        ys.append(targets)
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32)


def evaluate(model, held_out: list[str], per_sequence: dict, tracks_of: dict, entries, horizon: int, plot_path: Path,
             console) -> dict:  # fmt: skip
    """The held-out evaluation, printed, plotted (``plot_path``) and put into ``model.report``: per sequence the
    Spearman correlation per engine, how often the predicted best was best, and the trajectories (the selected
    output, unanchored, fused, each engine, the oracle); the predictions' calibration over them all."""
    from rich.table import Table
    from scipy.stats import spearmanr

    from arcoord.common.plots import plot_selector_report

    engines = list(model.engines)

    def stack(names):
        return stacked(per_sequence, names, model.settings)

    evaluation = {}
    table = Table(title=f"held-out sequences: Spearman of predicted and actual RPE over {horizon} frames")
    for column in ("sequence", *engines, "picked the best"):
        table.add_column(column)
    for name in held_out:
        x, y = stack([name])
        pred = model.predict_m(x)
        row = {}
        for k, engine in enumerate(engines):
            known = np.isfinite(y[:, k])
            row[engine] = float(spearmanr(pred[known, k], y[known, k]).statistic) if known.sum() > 10 else None
        both = np.isfinite(y).all(axis=1)
        row["picked_best"] = float(np.mean(np.argmin(pred[both], 1) == np.argmin(y[both], 1))) if both.any() else None
        row["frames_all_scored"] = int(both.sum())
        evaluation[name] = row
        table.add_row(name, *(f"{row[e]:.2f}" if row[e] is not None else "-" for e in engines),
                      f"{row['picked_best']:.0%}" if row["picked_best"] is not None else "-")  # fmt: skip
    console.print(table)
    evaluation_traj = selected_trajectories(model, {n: tracks_of[n] for n in held_out}, stack, entries)
    trajectories = Table(title="held-out sequences: the selected output (switching on predicted error) and each engine")
    for column in ("sequence", "trajectory", "ATE SE3 cm", "RPE10 cm", "largest jump cm", "switches"):
        trajectories.add_column(column)
    for name, rows in evaluation_traj.items():
        for label, r in rows.items():
            trajectories.add_row(name, label, *(f"{r[k] * 100:.2f}" if r[k] is not None else "-"
                                                 for k in ("ate_m", "rpe10_m", "jump_m")),
                                 str(r.get("switches", "")))  # fmt: skip
        evaluation[name]["trajectories"] = rows
    console.print(trajectories)
    if held_out:
        x_held, y_held = stack(held_out)
        calibration = calibration_bins(model.predict_m(x_held), y_held, engines)
        model.report["calibration"] = calibration
        plot = plot_selector_report(calibration, evaluation_traj, plot_path)
        console.print(f"plot: {plot}")
    model.report.update({"held_out": held_out, "horizon": horizon, "evaluation": evaluation})
    return evaluation


def _check_engines(engines, args, console) -> None:
    from arcoord.cli.vocab import ensure_vocabulary
    from arcoord.engines import registry

    for engine in engines:
        registry.preset(engine)  # an unknown name fails here, before any run
    if any(registry.preset(e).needs_vocabulary for e in engines):
        ensure_vocabulary(args.vocabulary, console)


def _write_report(model, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"schema": model.schema.to_json(), **model.report}, indent=2))


def run_train(args: argparse.Namespace) -> int:
    from rich.console import Console

    from arcoord.cli.accuracy import dataset_sequences
    from arcoord.selector.features import FeatureSchema
    from arcoord.selector.model import TrainSettings
    from arcoord.selector.training import train_model

    console = Console()
    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    _check_engines(engines, args, console)
    entries = [entry for data in args.data for entry in dataset_sequences(data)]
    schema = FeatureSchema(tuple(engines))
    per_sequence, tracks_of = sequence_data(entries, schema, args.horizon, args, console)
    train = [n for n, (split, _, _) in per_sequence.items() if split == "train"] or list(per_sequence)[:1]
    held_out = [n for n in per_sequence if n not in train]
    validation = args.validation or train[-1]
    if validation not in train:
        raise ArcoordError(f"validation sequence {validation!r} is not a training sequence ({', '.join(train)})")
    fit = [n for n in train if n != validation] or train
    settings = TrainSettings(kind=args.kind)
    x_fit, y_fit = stacked(per_sequence, fit, settings)
    x_val, y_val = stacked(per_sequence, [validation], settings)
    console.print(f"training on {', '.join(fit)} ({len(x_fit)} frames), validating on {validation}; "
                  f"held out: {', '.join(held_out) or 'none'}")  # fmt: skip
    model = train_model(schema, x_fit, y_fit, x_val, y_val, settings)
    evaluate(model, held_out, per_sequence, tracks_of, entries, args.horizon, args.out.with_suffix(".png"), console)
    model.report.update({"train": fit, "validation": validation})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)
    _write_report(model, args.out.with_suffix(".json"))
    console.print(f"model: {args.out} (report {args.out.with_suffix('.json')})")
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    """``arcoord selector evaluate``: a trained model's held-out evaluation again (this code's switcher and
    scoring), its report and plot written anew; the model file itself is not touched."""
    from rich.console import Console

    from arcoord.cli.accuracy import dataset_sequences
    from arcoord.selector.model import ErrorModel

    console = Console()
    model = ErrorModel.load(args.model)
    _check_engines(model.engines, args, console)
    trained_on = set(model.report.get("train", [])) | {model.report.get("validation")}
    entries = [entry for data in args.data for entry in dataset_sequences(data) if entry[0] not in trained_on]
    if not entries:
        raise ArcoordError(f"every sequence of {', '.join(map(str, args.data))} trained {args.model}: none to evaluate")
    horizon = int(model.report.get("horizon", 10))
    per_sequence, tracks_of = sequence_data(entries, model.schema, horizon, args, console)
    report = args.report or args.model.with_suffix(".json")
    evaluate(model, list(per_sequence), per_sequence, tracks_of, entries, horizon, report.with_suffix(".png"), console)
    _write_report(model, report)
    console.print(f"report: {report} (model {args.model}, unchanged)")
    return 0
