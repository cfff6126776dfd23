"""``arcoord bench accuracy`` end to end on a short rendered walk: engines and the selector's output scored."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import arcoord.cli.__main__ as cli


def test_the_selected_output_is_scored_beside_the_engines(render_walk, tmp_path: Path, capsys):
    """Through the real stack (router, gateway, decoder, vio, selector as processes; H.264 at 3.5 Mbit/s):
    the forwarding selector's output, turned from camera to body poses, is vio's trajectory."""
    walk = render_walk(8.0, seed=0, blur=True)
    out = tmp_path / "accuracy.json"
    argv = ["bench", "accuracy", "--dataset", str(walk), "--engines", "vio", "--max-frames", "150",
            "--json", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    report = json.loads(out.read_text())
    assert report["selector"] == "forwarding: no shipped model reads vio"
    (row,) = report["runs"]
    vio, selected = row["engines"]["vio"], row["selected"]
    assert vio["metric"] > 100 and abs(selected["metric"] - vio["metric"]) <= 2
    # the same poses: the same error, in the body frame the ground truth is given in (a camera/body mix-up:
    # the lever arm and the camera's rotation would show up as centimetres here)
    assert abs(selected["ate_se3_metric_m"] - vio["ate_se3_metric_m"]) < 2e-3
    assert vio["ate_se3_metric_m"] < 0.05
    assert row["selector"]["best_single"] == "vio" and abs(row["selector"]["ate_ratio"] - 1) < 0.1
    summary = report["summary"]["3.5mbps-lockstep"]["selected"]["all"]
    assert summary["sequences"] == 1 and np.isclose(summary["ate_ratio"], row["selector"]["ate_ratio"])
    printed = capsys.readouterr().out
    assert "selected" in printed and "selector (forwarding: no shipped model reads vio)" in printed
    assert (tmp_path / "accuracy-plots").is_dir()

    # the saved runs scored again (as after a change to the scoring) give the same figures, and no run at all
    again = tmp_path / "again.json"
    rescore = ["bench", "accuracy", "--dataset", str(walk), "--rescore", str(out), "--json", str(again)]
    assert cli.main(rescore) == 0
    rescored = json.loads(again.read_text())
    assert rescored["rescored_from"] == str(out) and rescored["runs"][0]["wall_s"] == row["wall_s"]
    assert rescored["runs"][0]["engines"] == row["engines"] and rescored["runs"][0]["selected"] == row["selected"]
    for saved in (tmp_path / "accuracy-plots").glob("*.npz"):
        saved.unlink()
    capsys.readouterr()
    assert cli.main(rescore) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "saved runs" in err[0] and ".npz" in err[0]


def test_a_missing_selector_model_is_one_clear_line(render_walk, tmp_path: Path, capsys):
    walk = render_walk(8.0, seed=0, blur=True)
    argv = ["bench", "accuracy", "--dataset", str(walk), "--engines", "vio", "--selector-model",
            str(tmp_path / "nowhere.pt"), "--json", str(tmp_path / "a.json")]  # fmt: skip
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere.pt" in err[0] and "selector train" in err[0]
    assert not (tmp_path / "a.json").exists()


def test_the_selector_model_option_names_what_runs(tmp_path: Path):
    """``--selector-model``: shipped (the default) runs the learned policy where a shipped model reads the engines and
    says so; where none does, or with ``none``, the stack forwards and the label says why."""
    from arcoord.cli.live import selector_model_option

    assert selector_model_option("shipped", ("orbslam3-mono-inertial", "vio")) == (
        "shipped", "learned, shipped model over vio+orbslam3-mono-inertial")  # fmt: skip
    assert selector_model_option("shipped", ("vio",)) == ("", "forwarding: no shipped model reads vio")
    assert selector_model_option("none", ("vio",)) == ("", "forwarding")
    model = tmp_path / "m.pt"
    model.write_bytes(b"")
    assert selector_model_option(str(model), ("vio",)) == (str(model.resolve()), f"learned {model}")


def test_the_contributions_plot_has_a_panel_per_oracle(tmp_path: Path):
    """Two engines each exact in half of a circle: each adds to both oracles; the plot is written."""
    from arcoord.cli.accuracy import plot_contributions
    from arcoord.common.accuracy import EngineRun, suite_oracles
    from arcoord.common.geometry import make_transform, so3_exp
    from arcoord.common.trajectory import Trajectory

    n = 300
    t = np.arange(n) / 30.0
    poses = np.stack([make_transform(so3_exp(np.array([0.0, 0.0, ti])), np.array([np.cos(ti), np.sin(ti), 0.0]))
                      for ti in t])  # fmt: skip
    gt = Trajectory.from_poses(np.int64(1e9) + np.round(t * 1e9).astype(np.int64), poses)

    def drifting(name, frames):
        T = poses.copy()
        step = np.zeros((n, 3))
        step[frames, 0] = 0.003
        T[:, :3, 3] += np.cumsum(step, axis=0)
        return EngineRun(name, gt.stamps_ns, np.ones(n, bool), T, np.ones(n, bool), np.zeros(n, np.int64),
                         ("TRACKING",) * n, np.full(n, 5.0))  # fmt: skip

    report = {"suite_oracle": {"3.5mbps-lockstep": suite_oracles([(gt, [drifting("a", slice(1, 151)),
                                                                        drifting("b", slice(151, n))])])}}  # fmt: skip
    added = report["suite_oracle"]["3.5mbps-lockstep"]["relative"]["added_by"]
    assert added["a"]["gain"] > 0.5 and added["b"]["gain"] > 0.5
    path = plot_contributions(report, tmp_path / "oracle.png")
    assert path is not None and path.stat().st_size > 10_000
    assert plot_contributions({"suite_oracle": {}}, tmp_path / "none.png") is None
