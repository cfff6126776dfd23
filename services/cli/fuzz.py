"""``arcoord fuzz``: coverage-guided fuzzing (atheris) of every parser an outsider reaches (``fuzz_targets``).

Each target runs in a process of its own (``fuzz_worker``: libFuzzer owns the process it runs in) for its number
of inputs (``--preset``: ``quick`` in the test suite, ``full`` for ``make fuzz``; ``--runs`` for all). Progress is
printed as the workers report it. The JSON says per target: inputs, how each was taken or rejected (by reason),
inputs per second, and any crash (an input that raised: kept in ``--artifacts``, with the worker's traceback).
Exit status 1 if any target crashed.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from arcoord.common.errors import ArcoordError

POLL_S = 5.0  # between two progress lines of a running target


def add_parser(sub) -> None:
    p = sub.add_parser("fuzz", help="coverage-guided fuzzing of every parser an outsider reaches")
    p.add_argument("targets", nargs="*", help="targets (default: all): " + ", ".join(_target_names()))
    p.add_argument("--preset", choices=("quick", "full"), default="full", help="inputs per target")
    p.add_argument("--runs", type=int, default=0, help="inputs for every target (instead of the preset's)")
    p.add_argument("--json", type=Path, default=Path("results/fuzz.json"))
    p.add_argument("--artifacts", type=Path, default=Path("results/fuzz-crashes"))
    p.set_defaults(func=run_fuzz)


def _target_names() -> list[str]:
    from arcoord.cli.fuzz_targets import TARGETS

    return list(TARGETS)


def fuzz_target(name: str, runs: int, work: Path, artifacts: Path, progress=print) -> dict:
    """Run target ``name`` for ``runs`` inputs in a worker process; its report, with ``crashed`` and the worker's
    last output lines when it did not finish cleanly."""
    report_path = work / f"{name}.json"
    log_path = work / f"{name}.log"
    started = time.monotonic()
    with open(log_path, "wb") as log_file:
        worker = subprocess.Popen(
            [sys.executable, "-m", "arcoord.cli.fuzz_worker", name, str(runs), str(report_path), str(artifacts)],
            stdout=log_file, stderr=subprocess.STDOUT, cwd=work,
        )  # fmt: skip
        while worker.poll() is None:
            try:
                worker.wait(POLL_S)
            except subprocess.TimeoutExpired:
                if report_path.exists():
                    done = json.loads(report_path.read_text())["inputs"]
                    progress(f"fuzz {name}: {done:,} of {runs:,} inputs, {time.monotonic() - started:.0f} s")
    report = json.loads(report_path.read_text()) if report_path.exists() else {"target": name, "inputs": 0}
    report["wall_s"] = round(time.monotonic() - started, 1)
    report["inputs_per_s"] = round(report["inputs"] / max(report.get("seconds", 0.0), 1e-9))
    report["exit_code"] = worker.returncode
    report["crashed"] = worker.returncode != 0 or not report.get("done", False)
    if report["crashed"]:
        lines = log_path.read_text(errors="replace").splitlines()
        report["output"] = [line for line in lines if not line.startswith(("#", "INFO:"))][-40:]
        # libFuzzer names an input by what it did: raised (crash-), ran past -timeout (timeout-), or took memory
        kept = [p for kind in ("crash", "timeout", "oom") for p in artifacts.glob(f"{kind}-*")]
        report["crash_inputs"] = sorted(map(str, kept))
    return report


def run_fuzz(args) -> int:
    from arcoord.cli.fuzz_targets import PRESETS, TARGETS

    names = args.targets or list(TARGETS)
    unknown = [n for n in names if n not in TARGETS]
    if unknown:
        raise ArcoordError(f"no fuzz target {', '.join(unknown)} (there are {', '.join(TARGETS)})")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    work = args.json.parent / f"{args.json.stem}-work"
    work.mkdir(parents=True, exist_ok=True)
    artifacts = args.artifacts.resolve()
    results = {}
    for name in names:
        runs = args.runs or PRESETS[args.preset][name]
        print(f"fuzz {name}: {runs:,} inputs", flush=True)
        r = fuzz_target(name, runs, work.resolve(), artifacts, progress=lambda line: print(line, flush=True))
        results[name] = r
        rejected = sum(v for k, v in r.get("counts", {}).items() if k.startswith("rejected:"))
        print(f"fuzz {name}: {r['inputs']:,} inputs in {r['wall_s']} s ({r['inputs_per_s']:,}/s), "
              f"{rejected:,} rejected, {'CRASHED' if r['crashed'] else 'no crash'}", flush=True)  # fmt: skip
        if r["crashed"]:
            print("\n".join(r["output"]), file=sys.stderr)
    args.json.write_text(json.dumps({"benchmark": "fuzz", "preset": args.preset, "targets": results}, indent=2))
    print(f"wrote {args.json}")
    return 1 if any(r["crashed"] for r in results.values()) else 0
