"""The scene contract: one RGB-D view of a table with its camera intrinsics and candidate objects.

Every scene source (real folders, built-in MuJoCo tabletops) produces `Scene` objects; everything
downstream (targets, trajectories, rendering, shards, detection) consumes only this.

Conventions (one place for them):
- Pixels: OpenCV convention, (u, v) = (column, row), pixel centres at integer coordinates.
- Camera frame: OpenCV, x right, y down, z forward, in metres (or the depth's own units when the
  depth is not metric, see `Scene.depth_metric`).
- Depth: float32 H×W, distance along the optical axis (z), 0 where missing.
- Boxes: (x0, y0, x1, y1) in pixels, x1/y1 exclusive edges.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

# Roles a candidate can play in a task: something to pick up, or a place to put things.
OBJECT = "object"
PLACE = "place"
ROLES = (OBJECT, PLACE)

# Labels that name receptacles: candidates with these words default to the PLACE role.
PLACE_WORDS = ("plate", "bowl", "tray", "bin", "basket", "box", "mat", "dish", "container", "pan")


# Colour words a person would use, with the RGB that reads as that word under table lighting:
# the sim paints its objects with them and the tabletop detector names what it finds with them.
PALETTE = (
    ("red", (0.82, 0.1, 0.1)), ("orange", (0.95, 0.48, 0.08)), ("yellow", (0.95, 0.85, 0.1)),
    ("green", (0.15, 0.62, 0.2)), ("blue", (0.12, 0.3, 0.85)), ("purple", (0.5, 0.2, 0.68)),
    ("pink", (0.95, 0.5, 0.7)), ("white", (0.93, 0.93, 0.92)), ("black", (0.07, 0.07, 0.08)),
    ("gray", (0.5, 0.5, 0.52)), ("cyan", (0.1, 0.75, 0.85)), ("brown", (0.45, 0.26, 0.12)),
)


def default_role(label: str) -> str:
    words = label.lower().replace("_", " ").replace("-", " ").split()
    return PLACE if any(w in PLACE_WORDS for w in words) else OBJECT


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the camera that took the scene (no distortion)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"intrinsic {name} is not a finite number: {v!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                   int(d["width"]), int(d["height"]))

    def scaled(self, sx: float, sy: float) -> "Intrinsics":
        """Intrinsics of the same camera after resizing the image by (sx, sy)."""
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, round(self.width * sx), round(self.height * sy))


@dataclass
class Candidate:
    """A candidate target: an object to pick or a place to put things."""

    label: str
    box: tuple[float, float, float, float]
    role: str = OBJECT
    score: float = 1.0
    mask: np.ndarray | None = field(default=None, repr=False)  # H×W bool, optional

    @classmethod
    def from_mask(cls, label: str, mask: np.ndarray, role: str = OBJECT, score: float = 1.0
                  ) -> "Candidate | None":
        """The candidate whose box is the tight box of a mask (x1/y1 exclusive); None if empty."""
        ys, xs = np.nonzero(mask)
        if not len(xs):
            return None
        box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
        return cls(label, box, role, score, np.asarray(mask, bool))

    @property
    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.box
        return (x0 + x1) / 2, (y0 + y1) / 2

    @property
    def size(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.box
        return x1 - x0, y1 - y0

    def to_dict(self) -> dict:
        return {"label": self.label, "box": [round(float(b), 2) for b in self.box],
                "role": self.role, "score": round(float(self.score), 4)}


@dataclass
class Scene:
    """One RGB-D view with intrinsics and candidates."""

    scene_id: str
    rgb: np.ndarray          # H×W×3 uint8, RGB order
    depth: np.ndarray        # H×W float32, metres (or relative units), 0 = missing
    intrinsics: Intrinsics
    candidates: list[Candidate]
    depth_metric: bool = True
    source: str = ""         # where it came from (folder or "sim:<seed>")
    meta: dict = field(default_factory=dict)

    @property
    def height(self) -> int:
        return self.rgb.shape[0]

    @property
    def width(self) -> int:
        return self.rgb.shape[1]

    def objects(self) -> list[Candidate]:
        return [c for c in self.candidates if c.role == OBJECT]

    def places(self) -> list[Candidate]:
        return [c for c in self.candidates if c.role == PLACE]
