"""`make bench`: the data engine's speed, size and memory figures, measured in one run.

    python -m dataengine.bench [--n 240] [--workers 2] [--memory-samples 600]
    python -m dataengine.bench --n 0 --memory-samples 10000    # the memory run alone (about 70 min)

Prints samples/s and rendered frames/s for two-target samples (grab_and_move) at 1280x720 on the
built-in scenes, the engine's time per rendered frame against a bare hand-region render (one
`mjr_render` + `mjr_readPixels` of the same mean region size) measured in the same process, disk
size per sample, the CPU time per sample of all processes (which moves less than the wall time
when others share the machine), the projected time for 16,000 samples (the start-up plus the
steady rate, found with a second, shorter run), and a worker's resident memory over a run of
samples. These are figures, never assertions: the machines are shared and noisy.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def bare_region_render_ms(width: int, height: int, repeats: int = 200) -> float:
    """One region render of the hand (colour + depth in one pass) at a given window size."""
    from dataengine.hand import HandAppearance, HandModel, HandPose, HandShape
    from dataengine.render import Region, RegionRenderer
    from schemas.scene import Intrinsics
    hand = HandModel()
    renderer = RegionRenderer(hand.model, hand.camera_id)
    hand.set_hand("right", HandShape(), HandAppearance())
    renderer.set_groups(*hand.render_groups)
    K = Intrinsics(920.0, 920.0, 639.5, 359.5, 1280, 720)
    target = np.array([0.0, 0.05, 0.75])
    d = np.array([-0.6, 0.5, 0.35])
    hand.point(HandPose(), target, d / np.linalg.norm(d), 0.12, 0.2, np.array([0.0, -0.8, -0.6]))
    from dataengine.render import hand_region
    r = hand_region(*hand.bounding_spheres(), K)
    cx, cy = r.x0 + r.w // 2, r.y0 + r.h // 2
    w, h = min(width, 1280), min(height, 720)
    x0 = int(np.clip(cx - w // 2, 0, 1280 - w)) & ~1
    y0 = int(np.clip(cy - h // 2, 0, 720 - h)) & ~1
    region = Region(x0, y0, w, h)
    for _ in range(10):
        renderer.render(hand.data, K, region)
    t = time.perf_counter()
    for _ in range(repeats):
        renderer.render(hand.data, K, region)
    ms = (time.perf_counter() - t) / repeats * 1000
    renderer.close()
    return ms


def memory_run(samples: int, every: int) -> list[tuple[int, float]]:
    """One engine making `samples` samples in turn over the built-in scenes; RSS every `every`."""
    from dataengine.config import load_config
    from dataengine.generation import SimSceneRef, load_source
    from dataengine.worker import Engine, SampleFailure, sample_seed
    cfg = load_config(None, tasks=("grab_and_move",))
    engine = Engine(cfg)
    scenes = [load_source(SimSceneRef(j)) for j in range(4)]
    trace = [(0, _rss_mb())]
    for i in range(samples):
        try:
            engine.make_sample(scenes[(i // 8) % len(scenes)], i, sample_seed(0, i))
        except SampleFailure:
            pass
        if (i + 1) % every == 0:
            trace.append((i + 1, _rss_mb()))
    engine.close()
    return trace


def _cpu_s() -> float:
    """CPU seconds used so far by this process and its finished children (the pool's workers)."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def _timed_run(n: int, workers: int, out: Path, cfg) -> tuple[float, float, dict]:
    """Wall seconds, CPU seconds (all processes, start-up included) and the report of one run."""
    from dataengine.generation import generate
    shutil.rmtree(out, ignore_errors=True)
    t, c = time.perf_counter(), _cpu_s()
    report = generate(n, out, workers=workers, seed=0, config=cfg, progress=sys.stderr.isatty())
    return time.perf_counter() - t, _cpu_s() - c, report


def throughput_figures(n: int, workers: int, out: Path) -> dict:
    """Two-target samples at 1280x720 with full videos: speed, the engine-to-bare-render ratio, size.

    A run's wall time includes its start-up (spawning workers, building the hand, the first
    scenes). A second, shorter run (two scene blocks a worker) separates the two: the steady rate
    is the difference in samples over the difference in wall time, and the 16,000-sample figure is
    the start-up plus 16,000 samples at that rate.
    """
    from dataengine.config import load_config
    cfg = load_config(None, tasks=("grab_and_move",))
    small = min(2 * workers * cfg.samples_per_scene_block, n // 2)
    wall_small = _timed_run(small, workers, out, cfg)[0] if small > 0 else None
    wall, cpu, report = _timed_run(n, workers, out, cfg)
    region = report["mean_region_pixels"]
    side = int(np.sqrt(region))
    bare = bare_region_render_ms(side, side)
    engine_ms = report["engine_ms_per_rendered_frame"]
    return {
        "samples": n, "workers": workers, "wall_s": round(wall, 1),
        "samples_per_s": round(n / wall, 2),
        "cpu_ms_per_sample": round(cpu / n * 1000, 1),
        "rendered_frames_per_s": round(report["rendered_frames"] / wall, 1),
        "frames_per_sample": round(report["frames"] / n, 1),
        "rendered_frames_per_sample": round(report["rendered_frames"] / n, 1),
        "mean_region_px": int(region),
        "engine_ms_per_rendered_frame": round(engine_ms, 2),
        "hand_render_ms_in_engine": round(report["render_ms_per_rendered_frame"], 2),
        "h264_encode_ms_in_engine": round(report["encode_ms_per_rendered_frame"], 2),
        "bare_region_render_ms": round(bare, 2),
        "ratio_engine_to_bare_render": round(engine_ms / bare, 2),
        "mb_per_sample": round(report["mb_per_sample"], 3),
        **_steady(n, wall, small, wall_small),
    }


def _steady(n: int, wall: float, small: int, wall_small: float | None) -> dict:
    if wall_small is None or wall <= wall_small:
        return {"steady_samples_per_s": None, "startup_s": None,
                "projected_minutes_for_16000": round(16000 * wall / n / 60, 1)}   # start-up counted 16,000/n times
    rate = (n - small) / (wall - wall_small)
    startup = max(wall_small - small / rate, 0.0)
    return {"steady_samples_per_s": round(rate, 2), "startup_s": round(startup, 1),
            "projected_minutes_for_16000": round((startup + 16000 / rate) / 60, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=240, help="samples in the throughput run (0 = skip)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="bench-out")
    ap.add_argument("--memory-samples", type=int, default=600, help="samples in the memory run (0 = skip)")
    args = ap.parse_args(argv)

    import dataengine  # noqa: F401  (EGL before mujoco)
    from dataengine.generation import LLVMPIPE_THREADS
    # The bare render runs as the workers' renders do (before this process makes a GL context).
    os.environ.setdefault("LP_NUM_THREADS", LLVMPIPE_THREADS)

    figures = {}
    if args.n > 0:
        figures.update(throughput_figures(args.n, args.workers, Path(args.out)))
    if args.memory_samples:
        every = max(1, args.memory_samples // 6)
        trace = memory_run(args.memory_samples, every)
        figures["worker_rss_mb"] = [[i, round(m, 1)] for i, m in trace]
        later = [m for i, m in trace if i >= args.memory_samples // 3]
        figures["worker_rss_growth_mb_after_first_third"] = round(max(later) - min(later), 1) if later else None
    print(json.dumps(figures, indent=1))
    f = figures
    if args.n > 0:
        print(f"\n{f['samples_per_s']} samples/s, {f['rendered_frames_per_s']} rendered frames/s with "
              f"{args.workers} workers; engine {f['engine_ms_per_rendered_frame']:.1f} ms per rendered frame vs "
              f"{f['bare_region_render_ms']:.1f} ms bare region render (ratio {f['ratio_engine_to_bare_render']}; "
              f"in the engine: hand render {f['hand_render_ms_in_engine']:.1f} ms, H.264 encode "
              f"{f['h264_encode_ms_in_engine']:.1f} ms, the rest "
              f"{f['engine_ms_per_rendered_frame'] - f['hand_render_ms_in_engine'] - f['h264_encode_ms_in_engine']:.1f} ms); "
              f"{f['mb_per_sample']} MB/sample; {f['cpu_ms_per_sample']:.0f} ms of CPU per sample, all processes; "
              + (f"steady {f['steady_samples_per_s']} samples/s after {f['startup_s']} s of start-up, so "
                 if f["steady_samples_per_s"] else "")
              + f"16,000 samples would take {f['projected_minutes_for_16000']} min")
    if args.memory_samples:
        print(f"worker memory: {f['worker_rss_mb'][0][1]} MB at the start, {f['worker_rss_mb'][-1][1]} MB after "
              f"{args.memory_samples} samples; growth after the first third "
              f"{f['worker_rss_growth_mb_after_first_third']} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
