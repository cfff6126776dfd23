"""``arcoord selector train`` end to end: a real engine run offline in its own process, cached, a model trained."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import arcoord.cli.__main__ as cli
from arcoord.selector.features import FeatureSchema
from arcoord.selector.model import ErrorModel


def test_train_runs_the_engine_caches_its_track_and_writes_a_loadable_model(render_walk, tmp_path: Path, capsys):
    walk = render_walk(8.0, seed=0, blur=True)  # the engines' tests' walk: rendered once per session
    out, cache = tmp_path / "model.pt", tmp_path / "cache"
    argv = ["selector", "train", "--data", str(walk), "--engines", "vio", "--max-frames", "150",
            "--out", str(out), "--cache", str(cache)]  # fmt: skip
    assert cli.main(argv) == 0
    track = next((cache / walk.name).glob("vio-*-150.npz"))
    model = ErrorModel.load(out, FeatureSchema(("vio",)))
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["train"] == [walk.name] and report["held_out"] == [] and report["epochs"] >= 1
    assert report["schema"]["engines"] == ["vio"]
    from arcoord.selector.dataset import EngineTrack

    cached = EngineTrack.load(track)
    assert len(cached.stamps_ns) == 150 and cached.valid[-50:].all()  # vio tracks the walk
    assert np.isfinite(model.predict_m(np.zeros((1, model.schema.size), np.float32))).all()
    # a second training reads the cache instead of running the engine again
    before = track.stat().st_mtime_ns
    assert cli.main(argv) == 0
    assert track.stat().st_mtime_ns == before
    assert "model:" in capsys.readouterr().out


def test_evaluate_scores_a_trained_model_on_what_it_did_not_train_on(render_walk, tmp_path: Path, capsys):
    """``selector evaluate``: the sequences the model trained on are left out (none left: one clear line); another
    walk is evaluated (the engine run offline, cached), the report and plot written anew with the training's
    metadata kept, and the model file untouched."""
    trained, other = render_walk(8.0, seed=0, blur=True), render_walk(7.0, seed=1)
    out, cache = tmp_path / "model.pt", tmp_path / "cache"
    common = ["--max-frames", "150", "--cache", str(cache)]
    assert cli.main(["selector", "train", "--data", str(trained), "--engines", "vio", "--out", str(out), *common]) == 0
    weights = out.read_bytes()
    assert cli.main(["selector", "evaluate", "--model", str(out), "--data", str(trained), *common]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none to evaluate" in err[0]
    report_path = tmp_path / "again.json"
    argv = ["selector", "evaluate", "--model", str(out), "--data", str(trained), str(other), "--report",
            str(report_path), *common]  # fmt: skip
    assert cli.main(argv) == 0
    report = json.loads(report_path.read_text())
    assert report["train"] == [trained.name] and report["held_out"] == [other.name]
    rows = report["evaluation"][other.name]["trajectories"]
    assert {"selected", "unanchored", "fused", "vio", "oracle"} <= set(rows)
    assert 0 < rows["vio"]["ate_m"] < 0.2 and rows["selected"]["ate_m"] == pytest.approx(rows["vio"]["ate_m"], rel=0.5)
    assert report_path.with_suffix(".png").stat().st_size > 0
    assert out.read_bytes() == weights and next((cache / other.name).glob("vio-*-150.npz"))


def test_calibration_bins_follow_the_predictions_quantiles():
    from arcoord.cli.selector import calibration_bins

    rng = np.random.default_rng(0)
    predicted = rng.uniform(0.001, 0.02, size=(500, 2))
    actual = np.column_stack([predicted[:, 0], 2.0 * predicted[:, 1]])  # one calibrated, one under-predicting
    actual[::7, 1] = np.nan  # unscored frames are left out
    bins = calibration_bins(predicted, actual, ("a", "b"), bins=5)
    assert [b["frames"] for b in bins["a"]] == [100] * 5
    for b in bins["a"]:
        assert b["actual_m"] == pytest.approx(b["predicted_m"])
    for b in bins["b"]:
        assert b["actual_m"] == pytest.approx(2.0 * b["predicted_m"])
    means = [b["predicted_m"] for b in bins["a"]]
    assert means == sorted(means)
