"""What every benchmark report says about how it was made: the command line and the machine."""

from __future__ import annotations

import argparse
import os
import platform


def command_line(name: str, args: argparse.Namespace) -> str:
    """``arcoord bench <name>`` with every option it ran with (defaults included), for the report."""
    skip = ("func", "command", "bench_command", "verbose")  # the parser's own, not the benchmark's
    options = (f"--{k.replace('_', '-')} {v}" for k, v in sorted(vars(args).items()) if k not in skip)
    return f"arcoord bench {name} " + " ".join(options)


def machine() -> dict:
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}
