import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))  # tests/synthetic.py helpers


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A few generated samples on small synthetic scenes: enough to run the hand-pose tools on."""
    from dataengine.generation import generate
    from test_generate import make_scenes, small_config
    scenes = make_scenes(tmp_path_factory.mktemp("hand-rgbd"), n=2)
    out = tmp_path_factory.mktemp("hand-data")
    generate(6, out, scenes=scenes, workers=1, seed=5, config=small_config(), progress=False)
    return out
