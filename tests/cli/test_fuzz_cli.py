"""``arcoord fuzz`` as the test suite runs it: every target, the quick preset's inputs each, through atheris in
worker processes. A crash (an input a parser's service would not survive) fails the run; so does a target whose
inputs never get past its first check, which would fuzz nothing."""

from __future__ import annotations

import json
import subprocess
import sys

from arcoord.cli.fuzz_targets import PRESETS, TARGETS


def test_every_parser_an_outsider_reaches_survives_the_quick_fuzz_run(tmp_path):
    out = tmp_path / "fuzz.json"
    run = subprocess.run([sys.executable, "-m", "arcoord.cli", "fuzz", "--preset", "quick", "--json", str(out),
                          "--artifacts", str(tmp_path / "crashes")], capture_output=True, text=True, timeout=600,
                         cwd=tmp_path)  # fmt: skip
    report = json.loads(out.read_text())["targets"]
    crashed = {name: r.get("output") for name, r in report.items() if r["crashed"]}
    assert run.returncode == 0 and not crashed, (crashed, run.stderr[-3000:])
    assert set(report) == set(TARGETS)
    for name, r in report.items():
        counts = r["counts"]
        rejected = {k: v for k, v in counts.items() if k.startswith("rejected:")}
        assert r["inputs"] >= PRESETS["quick"][name] - 1 and sum(counts.values()) == r["inputs"], name
        assert rejected and counts.get("accepted", 0) > 0, (name, counts)  # turned away, counted; some got past
    reasons = {k for r in report.values() for k in r["counts"] if k.startswith("rejected:")}
    assert len(reasons) >= 20  # the services' many checks, each seen
    assert not list((tmp_path / "crashes").glob("*-*"))
