"""Pointing motion: approach along the pointing ray, pauses, parabolic transfer between targets.

Paper, "Pointing Motion Generation":
  approach  p_h = p_t - d (tau + k Delta)                     (k counts down to 0 at the pause)
  transfer  p_vis = p_h + h_max (1 - (2 alpha - 1)^2) n_up     (alpha in [0, 1], motion progress)
Positions are of the index fingertip; d is the unit pointing direction. Time runs on a
minimum-jerk profile, so the hand speeds up and slows down as human reaches do, while the path is
exactly the paper's.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def min_jerk(t: np.ndarray) -> np.ndarray:
    """s(t) = 10 t^3 - 15 t^4 + 6 t^5: 0 -> 1 with zero velocity and acceleration at both ends."""
    t = np.clip(t, 0.0, 1.0)
    return t ** 3 * (10 - 15 * t + 6 * t * t)


def approach_trajectory(target: np.ndarray, d: np.ndarray, tau: float, length: float, n: int) -> np.ndarray:
    """Fingertip positions (n, 3) of p_h = p_t - d (tau + k Delta), from k Delta = length to 0.

    The last row is the pause position, tau short of the target along the pointing ray.
    """
    d = d / np.linalg.norm(d)
    k_delta = length * (1.0 - min_jerk(np.linspace(0.0, 1.0, n)))
    return target[None, :] - d[None, :] * (tau + k_delta)[:, None]


def slerp(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Unit vectors turning from a to b at fractions s (great-circle interpolation)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    omega = np.arccos(np.clip(a @ b, -1.0, 1.0))
    s = np.asarray(s, dtype=float)[:, None]
    if omega < 1e-6:
        out = (1 - s) * a + s * b
    else:
        out = (np.sin((1 - s) * omega) * a + np.sin(s * omega) * b) / np.sin(omega)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def transfer_trajectory(tip0: np.ndarray, d0: np.ndarray, tip1: np.ndarray, d1: np.ndarray,
                        h_max: float, n_up: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fingertip positions and pointing directions for frames 1..n of a transfer.

    Returns (tips (n, 3), directions (n, 3), alpha (n,)). Frame 0 (alpha = 0) is the previous
    pause, so it is not repeated; the last row (alpha = 1) is the next pause position.
    """
    alpha = min_jerk(np.arange(1, n + 1) / n)
    p_h = (1 - alpha)[:, None] * tip0[None] + alpha[:, None] * tip1[None]
    lift = h_max * (1.0 - (2.0 * alpha - 1.0) ** 2)
    p_vis = p_h + lift[:, None] * (n_up / np.linalg.norm(n_up))[None]
    return p_vis, slerp(d0, d1, alpha), alpha


@dataclass
class GesturePlan:
    """Per-frame fingertip position, pointing direction and wrist roll for one gesture video."""

    tips: np.ndarray                  # (F, 3)
    directions: np.ndarray            # (F, 3)
    rolls: np.ndarray                 # (F,)
    phases: list[str]                 # "approach" | "pause" | "transfer" per frame
    pauses: list[tuple[int, int]]     # [start, end) frame ranges, one per target, in order
    origin: np.ndarray                # the person's pointing origin (camera frame)
    taus: list[float]
    moving: np.ndarray = field(init=False)  # (F,) True where the pose differs from the last frame

    def __post_init__(self):
        same = np.zeros(len(self.tips), dtype=bool)
        same[1:] = (np.all(self.tips[1:] == self.tips[:-1], axis=1)
                    & np.all(self.directions[1:] == self.directions[:-1], axis=1)
                    & (self.rolls[1:] == self.rolls[:-1]))
        self.moving = ~same

    @property
    def num_frames(self) -> int:
        return len(self.tips)

    @property
    def keyframes(self) -> list[int]:
        """One frame per pause, its middle."""
        return [(a + b - 1) // 2 for a, b in self.pauses]


def _frames(duration: float, fps: int, limits: tuple[float, float]) -> int:
    """Whole frames nearest duration * fps (a pause's frames, a movement's frame intervals) that
    keep it within the limits: 0.35 s at 30 fps is 11 frames, not round(10.5) = 10 (0.333 s)."""
    lo = int(np.ceil(limits[0] * fps - 1e-9))
    hi = max(lo, int(np.floor(limits[1] * fps + 1e-9)))
    return max(2, min(max(int(round(duration * fps)), lo), hi))


def plan_gesture(targets: np.ndarray, origin: np.ndarray, n_up: np.ndarray, rng: np.random.Generator,
                 cfg, scale: float = 1.0, near: float = 0.15) -> GesturePlan:
    """Approach the first target, pause, then transfer to and pause at each further target.

    Each pointing direction runs from the person's pointing origin through the target, as when
    a person sights along the finger; `cfg` is a `MotionConfig`. At a pause the fingertip is at
    most cfg.max_reach * `scale` (the hand's) from the origin, where an arm reaches: a farther
    target's tau grows. An approach is shortened to fit between that and `near` from the origin.
    """
    targets = np.asarray(targets, dtype=float)
    dirs = targets - origin[None]
    reach = np.linalg.norm(dirs, axis=1)
    dirs /= reach[:, None]
    arm = cfg.max_reach * scale
    taus = [float(max(min(rng.uniform(*cfg.tau), 0.5 * r), r - arm)) for r in reach]
    rolls = np.radians(rng.uniform(*cfg.roll_deg, size=len(targets)))
    # The approach fits between `near` and an arm's reach (shortened where it does not) and starts
    # in front of the origin; the caller moves an origin it starts too close to back.
    length = float(min(rng.uniform(*cfg.approach_length), max(0.0, arm - near), max(0.0, reach[0] - taus[0] - 0.15)))

    tips, ds, rs, phases, pauses = [], [], [], [], []

    def pause(tip, d, roll):
        n = _frames(rng.uniform(*cfg.pause), cfg.fps, (cfg.pause[0], cfg.pause[1]))
        start = len(tips) - 1  # the arrival frame is the first frame at rest
        phases[-1] = "pause"
        for _ in range(n - 1):
            tips.append(tip)
            ds.append(d)
            rs.append(roll)
            phases.append("pause")
        pauses.append((start, start + n))

    speed = rng.uniform(*cfg.approach_speed)
    n = _frames(length / speed, cfg.fps, cfg.duration_limits)
    # n intervals, so n + 1 frames: the first shows the hand where it starts (it was n frames,
    # so an approach drawn to last 0.35 s lasted 0.30).
    for p in approach_trajectory(targets[0], dirs[0], taus[0], length, n + 1):
        tips.append(p)
        ds.append(dirs[0])
        rs.append(rolls[0])
        phases.append("approach")
    pause(tips[-1], dirs[0], rolls[0])

    for i in range(1, len(targets)):
        tip0, tip1 = tips[-1], targets[i] - dirs[i] * taus[i]
        speed = rng.uniform(*cfg.transfer_speed)
        n = _frames(np.linalg.norm(tip1 - tip0) / speed, cfg.fps, cfg.duration_limits)
        h_max = rng.uniform(*cfg.lift_height) if cfg.lift else 0.0
        p, d, alpha = transfer_trajectory(tip0, dirs[i - 1], tip1, dirs[i], h_max, n_up, n)
        p[-1] = tip1        # land exactly on the pause pose
        d[-1] = dirs[i]
        for j in range(n):
            tips.append(p[j])
            ds.append(d[j])
            rs.append((1 - alpha[j]) * rolls[i - 1] + alpha[j] * rolls[i])
            phases.append("transfer")
        pause(tips[-1], dirs[i], rolls[i])

    return GesturePlan(np.array(tips), np.array(ds), np.array(rs), phases, pauses, origin, taus)
