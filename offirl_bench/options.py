"""Options that commands share, for the suite's own commands and for plugins' (``offirl_bench.commands``).

A plugin's ``register(commands)`` adds its subparser and uses these, so that ``--threads``, ``--set`` and output
folders read the same everywhere; it never needs ``offirl_bench.cli``.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def folder(raw: str) -> Path:
    """An output folder named on the command line (an empty name is refused: it would mean the current one)."""
    if not raw.strip():
        raise argparse.ArgumentTypeError("an empty folder name; name the folder (use . for the current one)")
    return Path(raw)


def add_overrides_option(parser, help_text: str) -> None:
    """The ``--set KEY=VALUE ...`` option (several pairs per flag, and repeatable)."""
    parser.add_argument(
        "--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE", help=help_text
    )


def add_threads_option(parser, default: str = "auto") -> None:
    """The ``--threads`` option, for commands that run torch."""
    parser.add_argument(
        "--threads",
        default=default,
        help=f"torch CPU threads: a number, or auto (the cores other processes leave free, "
        f"looked at again every few seconds; see offirl_bench.threads) (default {default})",
    )


def set_threads(args) -> None:
    """Apply ``--threads``."""
    from offirl_bench.threads import parse_threads, use_threads

    use_threads(parse_threads(args.threads))
