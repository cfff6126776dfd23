"""``arcoord eval`` end to end through the umbrella CLI's main()."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import arcoord.cli.__main__ as cli


@pytest.fixture(autouse=True)
def only_the_eval_command(monkeypatch):
    """Build the CLI with this command alone, so the test does not depend on the others."""
    assert "evaluate" in cli.COMMAND_MODULES
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("evaluate",))


def test_eval_writes_json_and_plot(tum_pair, tmp_path: Path, capsys):
    gt, est = tum_pair
    report_path, plot_path = tmp_path / "report.json", tmp_path / "plot.png"
    rc = cli.main(["eval", "--gt", str(gt), "--est", str(est), "--align", "sim3",
                   "--delta", "1", "--delta-unit", "m", "--json", str(report_path), "--plot", str(plot_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "ATE translation" in out and "RPE rotation" in out

    report = json.loads(report_path.read_text())
    assert report["gt"] == str(gt) and report["est"] == str(est)
    assert report["association"] == {
        "gt_poses": 600, "est_poses": 592, "matched": 592, "matched_share_of_est": 1.0,
        "max_diff_s": 0.01, "offset_s": 0.0,
    }
    assert report["alignment"]["method"] == "sim3"
    assert report["alignment"]["scale"] == pytest.approx(1 / 0.9, rel=1e-3)
    assert 0.005 < report["ate"]["translation_m"]["rmse"] < 0.02  # the 1 cm noise per axis
    assert report["rpe"]["delta_unit"] == "m" and report["rpe"]["pairs"] > 5
    assert report["completion"]["coverage"] == pytest.approx(1 - (5 + 3) / 599, abs=1e-6)  # poses 5..596 of 0..599
    assert report["completion"]["time_to_first_pose_s"] == pytest.approx(5 / 30)
    assert report["scale_error"]["error"] == pytest.approx(1 / 0.9 - 1, rel=1e-2)

    png = plot_path.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_eval_se3_default_without_outputs(tum_pair, tmp_path: Path, capsys):
    gt, est = tum_pair
    assert cli.main(["eval", "--gt", str(gt), "--est", str(est)]) == 0
    assert "alignment se3" in capsys.readouterr().out
    assert not list(tmp_path.glob("*.json")) and not list(tmp_path.glob("*.png"))


def test_eval_missing_file_is_one_line_and_exit_1(tum_pair, tmp_path: Path, capsys):
    gt, _ = tum_pair
    rc = cli.main(["eval", "--gt", str(gt), "--est", str(tmp_path / "missing.txt")])
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith("arcoord: error:") and "missing.txt" in err and "not found" in err
    assert err.count("\n") == 1


def test_eval_reads_a_euroc_folder(euroc_excerpt_and_tum, tmp_path: Path):
    """The EuRoC ground truth of V1_01 against the same poses as a TUM file: no error at all."""
    folder, tum = euroc_excerpt_and_tum
    report_path = tmp_path / "r.json"
    rc = cli.main(["eval", "--gt", str(folder), "--est", str(tum), "--align", "yaw", "--json", str(report_path)])
    assert rc == 0
    report = json.loads(report_path.read_text())
    assert report["association"]["matched"] == report["association"]["gt_poses"] > 2000
    assert report["ate"]["translation_m"]["max"] < 1e-5
    assert report["completion"]["coverage"] > 0.999
