"""Test data in the shared folder (../shared next to the repo root, or $GESVLA_SHARED): used when
present, the test skipped with the reason otherwise; the product never needs it."""
import os
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("GESVLA_SHARED", Path(__file__).resolve().parents[2] / "shared"))


def shared_path(*parts: str) -> Path:
    path = SHARED.joinpath("data", *parts)
    if not path.exists():
        pytest.skip(f"shared test data not found at {path} (set GESVLA_SHARED to the shared folder)")
    return path


def needs_mediapipe() -> None:
    """Skip unless the optional [handpose] extra (MediaPipe) is installed."""
    from dataengine.keypoints import mediapipe_available
    if not mediapipe_available():
        pytest.skip("MediaPipe (the optional [handpose] extra) is not installed: `make handpose`")
