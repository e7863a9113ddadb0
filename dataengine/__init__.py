"""The gesture data engine: scenes -> targets -> trajectories -> hand -> render -> shards.

    import dataengine
    report = dataengine.generate(n=64, out="data")        # built-in MuJoCo scenes
    sample = dataengine.read_sample("data", 0)             # by MCAP index, not a scan
"""
import os

# MuJoCo picks its OpenGL platform at import time; offscreen EGL works on Mesa and NVIDIA alike.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def __getattr__(name):
    # Lazy, so `import dataengine` stays cheap for code that needs only one part. (The module is
    # `generation`, not `generate`: importing a submodule binds its name on the package, which
    # would hide this function once anything imported it.)
    if name == "generate":
        from dataengine.generation import generate
        return generate
    if name in ("read_sample", "Dataset", "Sample"):
        from dataengine import shards
        return getattr(shards, name)
    raise AttributeError(name)
