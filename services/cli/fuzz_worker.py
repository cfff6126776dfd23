"""One fuzz target under atheris (libFuzzer, guided by coverage of arcoord's own code), as its own process:
``python -m arcoord.cli.fuzz_worker TARGET RUNS REPORT_JSON ARTIFACT_DIR``.

libFuzzer ends the process itself when its runs are done (no Python code runs after it), so the target's counts
are written to ``REPORT_JSON`` as it goes and after the last input. An input that raises is a crash: libFuzzer
prints the traceback, keeps the input under ``ARTIFACT_DIR`` and exits non-zero.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import atheris

REPORT_EVERY = 2000  # inputs between two writes of the report


def main(argv: list[str]) -> None:
    name, runs, report_path, artifacts = argv[0], int(argv[1]), Path(argv[2]), Path(argv[3])
    warnings.simplefilter("error", RuntimeWarning)  # overflow or NaN in numpy: arithmetic on a value never checked
    with atheris.instrument_imports(include=["arcoord"]):
        from arcoord.cli.fuzz_targets import TARGETS

        target = TARGETS[name]()
    corpus = Path(tempfile.mkdtemp(prefix=f"arcoord-fuzz-{name}-"))
    for k, seed in enumerate(target.seeds()):
        (corpus / f"seed-{k}").write_bytes(seed)
    artifacts.mkdir(parents=True, exist_ok=True)
    started, inputs = time.monotonic(), [0]

    def report(done: bool) -> None:
        elapsed_s = time.monotonic() - started
        data = {"target": name, "inputs": inputs[0], "runs": runs, "done": done, "seconds": elapsed_s,
                "counts": dict(sorted(target.counts.items()))}  # fmt: skip
        tmp = report_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, report_path)

    def one_input(data: bytes) -> None:
        target(data)
        inputs[0] += 1
        if inputs[0] >= runs - 1 or inputs[0] % REPORT_EVERY == 0:  # libFuzzer may count one run we never see
            report(inputs[0] >= runs - 1)

    args = [sys.argv[0], f"-runs={runs}", f"-max_len={target.max_len}", f"-artifact_prefix={artifacts}/",
            "-print_final_stats=1", "-seed=1", "-timeout=10", "-rss_limit_mb=2048", str(corpus)]  # fmt: skip
    atheris.Setup(args, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main(sys.argv[1:])
