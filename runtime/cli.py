"""Subcommands of the inference core: `steinswarm demo` and `steinswarm bench core`."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Placeholder until the core lands (filled in by issue 2)."""
