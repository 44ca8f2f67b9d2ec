"""Command-line helpers shared by the experiment scripts."""

from __future__ import annotations

import argparse

from ecjax.sweeps.store import check_name


def add_output_arguments(parser: argparse.ArgumentParser, default_name: str) -> None:
    """``--out`` (results root) and ``--name`` (sub-folder) for a script that saves a sweep."""
    parser.add_argument("--out", default="results", help="results root folder")
    parser.add_argument("--name", default=default_name, help="results sub-folder")


def check_output_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuses a ``--name`` that is not a plain folder name (exits with status 2, writes nothing)."""
    try:
        check_name(args.name)
    except ValueError as e:
        parser.error(f"argument --name: {e}")
