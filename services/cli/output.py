"""The CLI's rich console: the terminal's width, or room for the wide tables when the output is a file or pipe."""

from __future__ import annotations

PIPE_WIDTH = 170  # columns when stdout is not a terminal (``make demo | tee``, CI logs)


def make_console():
    from rich.console import Console

    console = Console()
    return console if console.is_terminal else Console(width=PIPE_WIDTH)
