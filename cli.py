"""Command-line shells over the Python API: `gesdata` (data engine) and `gestrain` (trainer).

Each command parses flags, calls one API function and turns user errors into one clear line and
a non-zero exit; the work itself lives in dataengine/, sim/ and trainer/.
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import typer

gesdata = typer.Typer(
    help="Gesture data engine: RGB-D table scenes -> pointing-gesture videos in MCAP shards.",
    no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)
gestrain = typer.Typer(
    help="GesVLA trainer: stage 1 intent model (VLM_int), stage 2 policy, evaluation.",
    no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)


def gesdata_main() -> None:
    gesdata()


def gestrain_main() -> None:
    gestrain()


if __name__ == "__main__":
    gesdata_main()
