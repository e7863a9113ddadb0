"""MCAP shards: writing samples as time ranges on Foxglove schemas, and reading them back by index.

The topic layout and the format version live in `schemas/shard.py`; this module is the only code
that knows how a `Sample` maps onto MCAP records. Reading uses the file's summary: the sample's
time range comes from the `gesvla.samples` metadata record and the messages from a time-range
query over the chunk indexes, so reading sample i never scans the file.
"""
from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set
from zstandard import ZstdError

from dataengine import fileio
from dataengine.errors import UserError
from schemas import landmarks as LM
from schemas import shard as S
from schemas.scene import Intrinsics

LANDMARKS_SCHEMA = {
    "title": "gesvla hand landmarks",
    "description": "The 21 hand landmarks (MediaPipe order) of one frame: pixels, camera-frame points "
                   "(metres), and whether each is in the image and not hidden by the scene.",
    "type": "object",
    "properties": {
        "sample": {"type": "integer"}, "frame": {"type": "integer"},
        "pixels": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "points": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "visible": {"type": "array", "items": {"type": "boolean"}},
    },
}


LANDMARKS_SCHEMA_AT = "dataengine/shards.py, LANDMARKS_SCHEMA: pixels are 21 [u, v], points 21 [x, y, z]"
LABEL_SCHEMA_AT = "schemas/sample_label.schema.json"


@lru_cache(maxsize=1)
def label_schema() -> dict:
    return json.loads((Path(S.__file__).parent / "sample_label.schema.json").read_text())


@lru_cache(maxsize=1)
def _label_validators():
    """The label schema compiled by fastjsonschema (the check on every read: 0.06 ms against
    jsonschema's 1.6), and jsonschema's validator, which words the message of a failed label."""
    import fastjsonschema
    import jsonschema
    schema = label_schema()
    return fastjsonschema.compile(schema), jsonschema.validators.validator_for(schema)(schema)


def label_problem(label) -> str | None:
    """Where a label breaks its schema ("label does not match the schema: 'fy' is a required
    property at intrinsics"), or None."""
    import fastjsonschema
    fast, full = _label_validators()
    try:
        fast(label)
        return None
    except fastjsonschema.JsonSchemaException as e:
        error = next(iter(full.iter_errors(label)), None)
        if error is None:   # the two differ on what a label may be: the stricter one says why
            return f"label does not match the schema: {e.message}"
    return f"label does not match the schema: {error.message} at {'/'.join(map(str, error.path)) or 'its top'}"


def foxglove_schema(schema: dict, full: str) -> dict:
    """The JSON Schema a shard's channel carries: `schema` without the arrays of arrays.

    Foxglove types a JSON channel from its schema and refuses the whole topic on a construct it
    cannot type, an array whose items are arrays among them (its open-source loader,
    parseJsonSchema: "Unsupported type "array" for array item pixels"), or an object that lists no
    properties, so /hand/landmarks and /sample/label opened as errors. Arrays of arrays are left out
    of `properties` (still `required`): they are in every message, Foxglove shows them as they are,
    and the description names them and `full`, where the full schema is (the label's is the one
    `gesdata inspect --check` validates against). An object without `properties` gets an empty one.
    """
    left_out = []

    def strip(node: dict, path: str) -> dict:
        node = dict(node)
        if node.get("type") == "object":
            props = {}
            for name, sub in node.get("properties", {}).items():
                items = sub.get("items") if sub.get("type") == "array" else None
                if isinstance(items, dict) and items.get("type") == "array":
                    left_out.append(path + name)
                    continue
                props[name] = strip(sub, f"{path}{name}.")
            node["properties"] = props
        elif node.get("type") == "array" and isinstance(node.get("items"), dict):
            node["items"] = strip(node["items"], f"{path[:-1]}[].")
        return node

    out = strip(schema, "")
    if left_out:
        out["description"] = (f"{schema.get('description', '')} Not typed here, as Foxglove cannot type arrays "
                              f"of arrays, but in every message: {', '.join(left_out)} (the full schema: {full}).").strip()
    return out


@dataclass
class Sample:
    """One sample: what the worker makes and what a reader gives back."""

    label: dict
    video: list[tuple[int, bytes]]          # (frame index, H.264 packet) for frames that change
    keyframes: list[tuple[int, bytes]]      # (frame index, JPEG), one per pause
    depth_mm: np.ndarray                    # (H, W) uint16 scene depth, DEPTH_UNITS_PER_METRE units/m
    landmarks_px: np.ndarray                # (F, 21, 2) float32
    landmarks_cam: np.ndarray               # (F, 21, 3) float32
    visible: np.ndarray                     # (F, 21) bool
    stats: dict = field(default_factory=dict)
    where: str = ""                         # "SHARD: sample I" for one read back, for error messages

    def _named(self, problem: str) -> str:
        return f"{self.where or 'sample ' + str(self.label.get('sample_index'))}: {problem}"

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_dict(self.label["intrinsics"])

    def depth(self) -> np.ndarray:
        """The scene depth, float32 metres (or the depth's own units), 0 = missing."""
        return self.depth_mm.astype(np.float32) / S.DEPTH_UNITS_PER_METRE

    def frames(self) -> list[np.ndarray]:
        """All `num_frames` RGB frames; a frame that was not stored repeats the previous one."""
        import av
        from dataengine.video import decode_h264
        if not self.video:
            listed = len(self.label.get("video_frames") or [])
            raise UserError(self._named(f"has no video messages, though its label lists {listed} video frames"
                                        if listed else "has no video (made with --no-video); use keyframe_images()"))
        try:
            decoded = decode_h264([p for _, p in self.video])
        except av.error.FFmpegError as e:
            raise UserError(self._named(f"its video does not decode ({e})")) from None
        stored = [f for f, _ in self.video]
        if len(decoded) != len(stored):
            raise UserError(self._named(f"its video decodes to {len(decoded)} frames, and holds {len(stored)}"))
        out, j = [], -1
        for k in range(self.label["num_frames"]):
            while j + 1 < len(stored) and stored[j + 1] <= k:
                j += 1
            out.append(decoded[max(j, 0)])
        return out

    def keyframe_images(self, reduce: int = 1) -> list[np.ndarray]:
        """The RGB keyframes; `reduce` 2, 4 or 8 decodes them at that fraction of the size (JPEG's
        own DCT scaling: several times faster than decoding in full and resizing)."""
        flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}
        if reduce not in flags:
            raise ValueError(f"reduce must be 1, 2, 4 or 8, got {reduce!r}")
        out = []
        for k, b in self.keyframes:
            try:
                out.append(fileio.decode_image(b, flags[reduce])[:, :, ::-1])
            except fileio.BadImage:
                raise UserError(self._named(f"its keyframe image {k} is not a readable JPEG")) from None
        return out


# --- writing -----------------------------------------------------------------------------------

def _read_depth(schema: str, data: bytes) -> np.ndarray:
    """A /camera/depth message as (H, W) uint16: RawImage 16UC1 (format v2), or the 16-bit PNG
    CompressedImage of v1 shards."""
    if schema == "foxglove.RawImage":
        img = RawImage()
        img.ParseFromString(data)
        if img.encoding != "16UC1" or img.step < 2 * img.width or len(img.data) != img.height * img.step:
            raise ValueError(f"its depth image is {img.encoding or 'of no encoding'} {img.width}x{img.height} in "
                             f"{len(img.data)} bytes of rows of {img.step}: not 16UC1 as the writer makes it")
        rows = np.frombuffer(img.data, np.uint8).reshape(img.height, img.step)
        return rows[:, :2 * img.width].view("<u2").astype(np.uint16)
    img = CompressedImage()
    img.ParseFromString(data)
    return fileio.decode_image(img.data, cv2.IMREAD_UNCHANGED)


@lru_cache(maxsize=1)
def _library() -> str:
    """The MCAP header's library field: the writer and its version, as the MCAP spec asks."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        ours = version("gesvla-toolkit")
    except PackageNotFoundError:   # run from a source tree that is not installed
        ours = "unknown"
    return f"gesvla-dataengine {ours}; mcap {version('mcap')}"


def _stamp(msg, t_ns: int):
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)
    return msg


def _color(r, g, b, a=1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


_TARGET_COLOURS = [(1.0, 0.85, 0.1), (0.1, 0.9, 1.0), (1.0, 0.3, 0.9), (0.4, 1.0, 0.3)]


# Foxglove's annotation coordinates start at the top-left corner of the top-left pixel; a label's
# pixels are OpenCV's, which start at that pixel's centre. Boxes already run along pixel edges.
FOXGLOVE_PIXEL = 0.5


def _annotations(t_ns: int, label: dict, px: np.ndarray, vis: np.ndarray) -> ImageAnnotations:
    ann = ImageAnnotations()
    pts = ann.points.add()
    _stamp(pts, t_ns)
    pts.type = PointsAnnotation.LINE_LIST
    pts.thickness = 2
    pts.outline_color.CopyFrom(_color(0.2, 1.0, 0.4, 0.9))
    # Repeated fields filled with add(...): a message built and then copied in by append costs
    # twice as much, and these are a shard writer's main work (a message per stored frame).
    xy = (px.astype(np.float64) + FOXGLOVE_PIXEL).tolist()
    add = pts.points.add
    for a, b in LM.EDGES:
        add(x=xy[a][0], y=xy[a][1])
        add(x=xy[b][0], y=xy[b][1])
    dots = ann.points.add()
    _stamp(dots, t_ns)
    dots.type = PointsAnnotation.POINTS
    dots.thickness = 5
    add, colour = dots.points.add, dots.outline_colors.add
    for i in range(LM.COUNT):
        add(x=xy[i][0], y=xy[i][1])
        if vis[i]:
            colour(r=1.0, g=0.2, b=0.2, a=1.0)
        else:
            colour(r=0.5, g=0.5, b=0.5, a=1.0)
    for t in label["targets"]:
        c = _TARGET_COLOURS[t["order"] % len(_TARGET_COLOURS)]
        circle = ann.circles.add()
        _stamp(circle, t_ns)
        circle.position.x, circle.position.y = (c + FOXGLOVE_PIXEL for c in t["pixel"])
        circle.diameter = 18
        circle.thickness = 3
        circle.outline_color.CopyFrom(_color(*c))
        box = ann.points.add()
        _stamp(box, t_ns)
        box.type = PointsAnnotation.LINE_LOOP
        box.thickness = 2
        box.outline_color.CopyFrom(_color(*c, 0.8))
        x0, y0, x1, y1 = t["box"]
        for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1)):
            box.points.add(x=float(x), y=float(y))
        text = ann.texts.add()
        _stamp(text, t_ns)
        text.position.x, text.position.y = t["box"][0], t["box"][1] - 4
        text.text = f"{t['order'] + 1}. {t['verb']} {t['label']}"
        text.font_size = 16
        text.text_color.CopyFrom(_color(*c))
        text.background_color.CopyFrom(_color(0, 0, 0, 0.6))
    return ann


class ShardWriter:
    """Writes samples one after another on a shard clock; the file appears only when closed.

    Until `close`, data goes to `<name>.partial`; a crash leaves only that, which resume removes.
    """

    def __init__(self, path: str | Path, config_hash: str):
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        try:
            self._f = open(self.partial, "wb")
        except OSError as e:
            raise UserError(f"{self.partial}: cannot write ({e.strerror})") from None
        # With the data section's CRC in the DataEnd record (off by default in the MCAP writer):
        # a resumed run checks it, and the footer's summary CRC, to find a changed byte.
        self._w = Writer(self._f, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD,
                         enable_data_crcs=True)
        self._w.start(profile=S.PROFILE, library=_library())
        self.config_hash = config_hash
        self.clock = S.FIRST_SAMPLE_NS
        self.samples: list[tuple[int, int, int]] = []   # (sample index, start_ns, end_ns)
        ch = {}
        for topic, cls in ((S.VIDEO, CompressedVideo), (S.KEYFRAMES, CompressedImage), (S.DEPTH, RawImage),
                           (S.CALIBRATION, CameraCalibration), (S.ANNOTATIONS, ImageAnnotations)):
            sid = self._schema(cls)
            ch[topic] = self._w.register_channel(topic, "protobuf", sid)
        lm_schema = self._w.register_schema("gesvla.HandLandmarks", "jsonschema",
                                            json.dumps(foxglove_schema(LANDMARKS_SCHEMA, LANDMARKS_SCHEMA_AT)).encode())
        ch[S.LANDMARKS] = self._w.register_channel(S.LANDMARKS, "json", lm_schema)
        label_sid = self._w.register_schema("gesvla.SampleLabel", "jsonschema",
                                            json.dumps(foxglove_schema(label_schema(), LABEL_SCHEMA_AT)).encode())
        ch[S.LABEL] = self._w.register_channel(S.LABEL, "json", label_sid)
        self._ch = ch
        self._sequence: dict[int, int] = {}

    def _schema(self, cls) -> int:
        return self._w.register_schema(cls.DESCRIPTOR.full_name, "protobuf",
                                       build_file_descriptor_set(cls).SerializeToString())

    @property
    def size(self) -> int:
        return self._f.tell()

    def _add(self, topic: str, t_ns: int, data: bytes) -> None:
        # Each channel numbers its messages 1, 2, 3, ... in the shard (MCAP's `sequence`, which
        # means "not numbered" at 0): a reader or tool can tell a message missing from a topic.
        channel = self._ch[topic]
        self._sequence[channel] = sequence = self._sequence.get(channel, 0) + 1
        self._w.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence)

    def write(self, sample: Sample) -> None:
        label = sample.label
        fps = label["fps"]
        start = self.clock
        frame_ns = lambda k: start + round(k * 1e9 / fps)  # noqa: E731
        end = frame_ns(label["num_frames"] - 1)
        label["start_ns"], label["end_ns"] = start, end
        K = Intrinsics.from_dict(label["intrinsics"])
        # Strict JSON (a NaN would be a bare token that Foxglove's and most parsers refuse): a
        # value that is not a number is a bug upstream, and raises here rather than be written.
        self._add(S.LABEL, start, json.dumps(label, separators=(",", ":"), allow_nan=False).encode())
        cal = CameraCalibration(frame_id=S.FRAME_ID, width=K.width, height=K.height, distortion_model="plumb_bob",
                                D=[0.0] * 5, K=K.K.reshape(-1).tolist(), R=np.eye(3).reshape(-1).tolist(),
                                P=np.hstack([K.K, np.zeros((3, 1))]).reshape(-1).tolist())
        self._add(S.CALIBRATION, start, _stamp(cal, start).SerializeToString())
        # Raw 16UC1, which Foxglove shows with its depth colour maps: it decodes a CompressedImage
        # PNG through the browser, to 8 bits (depth in millimetres came out near black; as raw
        # depth, its Image panel's default range still shows a tabletop dark, which the layout of
        # `inspect --layout` sets right: README). In the
        # zstd chunk it takes about the room the PNG did (70 against 93 kB on the built-in scenes).
        mm = np.ascontiguousarray(sample.depth_mm, dtype="<u2")
        depth = RawImage(frame_id=S.FRAME_ID, width=mm.shape[1], height=mm.shape[0], encoding="16UC1",
                         step=2 * mm.shape[1], data=mm.tobytes())
        self._add(S.DEPTH, start, _stamp(depth, start).SerializeToString())
        stored = dict(sample.video)
        keyframes = dict(sample.keyframes)
        for k in range(label["num_frames"]):
            t = frame_ns(k)
            if k in stored:
                msg = CompressedVideo(frame_id=S.FRAME_ID, data=stored[k], format="h264")
                self._add(S.VIDEO, t, _stamp(msg, t).SerializeToString())
            # With each picture stored: a video frame, and a keyframe (a pause frame, which the
            # video does not store; a --no-video shard's only pictures).
            if k in stored or k in keyframes:
                ann = _annotations(t, label, sample.landmarks_px[k], sample.visible[k])
                self._add(S.ANNOTATIONS, t, ann.SerializeToString())
            if k in keyframes:
                msg = CompressedImage(frame_id=S.FRAME_ID, format="jpeg", data=keyframes[k])
                self._add(S.KEYFRAMES, t, _stamp(msg, t).SerializeToString())
            lm = {"sample": label["sample_index"], "frame": k,
                  "pixels": np.round(sample.landmarks_px[k].astype(np.float64), 2).tolist(),
                  "points": np.round(sample.landmarks_cam[k].astype(np.float64), 5).tolist(),
                  "visible": sample.visible[k].tolist()}
            self._add(S.LANDMARKS, t, json.dumps(lm, separators=(",", ":"), allow_nan=False).encode())
        # A chunk boundary per sample: reading one sample then touches only its own chunks.
        self._w.flush()
        self.samples.append((label["sample_index"], start, end))
        self.clock = end + S.SAMPLE_GAP_NS

    def close(self) -> Path:
        """Finish the file (summary, indexes, metadata), make it durable, then give it its name."""
        self._w.add_metadata(S.META_FORMAT, {"format": S.FORMAT, "version": str(S.VERSION),
                                             "config_hash": self.config_hash})
        self._w.add_metadata(S.META_SAMPLES, {str(i): f"{a} {b}" for i, a, b in self.samples})
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.partial, self.path)
        fileio.fsync_folder(self.path.parent)   # the name too: a power cut then keeps the shard
        return self.path

    def abort(self) -> None:
        try:
            self._f.close()
        except OSError:    # flushing what is buffered can fail the way the write did (a full disk)
            pass
        finally:
            self.partial.unlink(missing_ok=True)


# --- reading -----------------------------------------------------------------------------------

# What reading a damaged shard raises, from the MCAP reader and the decoders under it.
_DAMAGED = (McapError, ValueError, EOFError, OSError, struct.error, DecodeError, ZstdError)


_MAGIC = b"\x89MCAP0\r\n"
_FOOTER = struct.Struct("<BQQQI")    # opcode, record length, summary start, summary offset start, summary CRC
_DATA_END = struct.Struct("<BQI")    # opcode, record length, data section CRC


def crc_problem(path: str | Path) -> str | None:
    """Why a shard's bytes are not those its writer wrote, from MCAP's own CRCs, or None.

    Opening a shard reads only its summary, and a chunk's CRC is checked only when the chunk is
    read, so a changed byte that keeps the file's size was found only by decoding every sample.
    This reads the whole file once (about 1.5 GB/s here from the page cache) and checks the data
    section's CRC (in the DataEnd record) and the summary's (in the footer). A CRC of 0 was not
    computed by its writer and is not checked: shards of earlier gesdata versions have no
    data-section CRC.
    """
    path = Path(path)
    try:
        with fileio.open_regular(path) as f:
            return _crc_problem(f)
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"


def _crc_problem(f) -> str | None:
    size = f.seek(0, os.SEEK_END)
    if size < 2 * len(_MAGIC) + _DATA_END.size + _FOOTER.size:
        return "too short for an MCAP file"
    footer_at = size - _FOOTER.size - len(_MAGIC)
    f.seek(footer_at)
    tail = f.read(_FOOTER.size + len(_MAGIC))
    if len(tail) < _FOOTER.size + len(_MAGIC):
        return "changed size while being read"
    op, length, summary_start, _, summary_crc = _FOOTER.unpack(tail[:_FOOTER.size])
    if tail[_FOOTER.size:] != _MAGIC or op != 0x02 or length != _FOOTER.size - 9:
        return "no MCAP footer at its end"
    data_end_at = (summary_start or footer_at) - _DATA_END.size
    if not len(_MAGIC) <= data_end_at <= footer_at - _DATA_END.size:
        return f"its footer gives a summary start ({summary_start}) outside the file"
    f.seek(data_end_at)
    record = f.read(_DATA_END.size)
    if len(record) < _DATA_END.size:
        return "changed size while being read"
    op, length, data_crc = _DATA_END.unpack(record)
    if op != 0x0F or length != 4:
        return "no DataEnd record where its footer says the data section ends"
    f.seek(0)
    data_ok = not data_crc or _crc(f, data_end_at) == data_crc
    f.seek(data_end_at + _DATA_END.size)
    summary_ok = not summary_crc or _crc(f, footer_at + _FOOTER.size - 4 - f.tell()) == summary_crc
    if os.fstat(f.fileno()).st_size != size:
        return "changed size while being read"
    if not data_ok:
        return "its data section's CRC does not match: bytes changed since it was written"
    if not summary_ok:
        return "its summary's CRC does not match: bytes changed since it was written"
    return None


def _crc(f, n: int, block: int = 8 << 20) -> int:
    """CRC-32 of the next n bytes of a file."""
    crc = 0
    while n > 0:
        data = f.read(min(block, n))
        if not data:
            break
        crc = zlib.crc32(data, crc)
        n -= len(data)
    return crc


def _label_frames_problem(label: dict, sample_index: int) -> str | None:
    """What the schema cannot say of a label a reader relies on: whose it is, that its frames
    fill its time range (a num_frames of 10**12 was allocated), that its camera and targets are
    numbers (JSON's NaN passes a schema's "number"), and that each target's box is in the image,
    its pixel in its box and its point in front of the camera (a pixel of 1e9 had been trained on)."""
    if label["sample_index"] != sample_index:
        return f"its label is sample {label['sample_index']}'s"
    span = label["end_ns"] - label["start_ns"]
    if span < 0 or round(span * label["fps"] / 1e9) != label["num_frames"] - 1:
        return (f"its label's {label['num_frames']} frames at {label['fps']} fps do not fill its time range "
                f"({label['start_ns']} to {label['end_ns']} ns)")
    K = label["intrinsics"]
    numbers = [K[k] for k in ("fx", "fy", "cx", "cy")]
    numbers += [x for t in label["targets"] for key in ("box", "pixel", "point") for x in t[key]]
    if not np.isfinite(numbers).all():
        return "its label's intrinsics or target boxes, pixels or points are not all finite numbers"
    W, H = K["width"], K["height"]
    for t in label["targets"]:
        (x0, y0, x1, y1), (u, v), z = t["box"], t["pixel"], t["point"][2]
        # A box runs along pixel edges and a pixel (OpenCV's) is in it when the box covers part of
        # it: x0 - 1 < u < x1. A little slack for the rounding of what the label stores, and a pixel
        # past the far edges for an odd-sized scene's last column or row (dropped for H.264; its
        # boxes were not cut with it before sampler 4).
        e = 0.01
        if not (-e <= x0 <= x1 <= W + 1 + e and -e <= y0 <= y1 <= H + 1 + e):
            return (f"its label's target {t['order']} has a box {_numbers(t['box'])} that is not inside the "
                    f"{W}x{H} image")
        if not (x0 - 1 - e <= u <= x1 + e and y0 - 1 - e <= v <= y1 + e):
            return f"its label's target {t['order']} has a pixel {_numbers(t['pixel'])} outside its box"
        if z <= 0:
            return (f"its label's target {t['order']} has a point {_numbers(t['point'])} that is not in front "
                    "of the camera")
    return None


def _numbers(xs) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in xs) + "]"


def _why(e: Exception) -> str:
    return str(e) or type(e).__name__     # some of them carry no message


MCAP_MAGIC = b"\x89MCAP0\r\n"   # every MCAP file's first (and last) 8 bytes


class ShardReader:
    """Random access to the samples of one shard through its summary and chunk indexes."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self._f = fileio.open_regular(self.path)   # a FIFO blocked, /dev/zero read as an empty file
        except OSError as e:
            raise UserError(f"{self.path}: cannot open ({e.strerror or e})") from None
        try:
            # Chunk CRCs are checked as chunks are read (no measurable cost), so a shard corrupted
            # inside a chunk fails loudly instead of decoding to wrong bytes.
            self._r = make_reader(self._f, validate_crcs=True)
            summary = self._r.get_summary()
            meta = {m.name: m.metadata for m in self._r.iter_metadata()}
        except (*_DAMAGED, AssertionError, KeyError) as e:
            self._f.seek(0)
            head = self._f.read(len(MCAP_MAGIC))
            self._f.close()
            if head and head != MCAP_MAGIC[:len(head)]:   # not cut short: another kind of file
                raise UserError(f"{self.path}: not an MCAP file (it does not start with MCAP's magic bytes)") from None
            why = "empty file" if self.path.stat().st_size == 0 else _why(e)
            raise UserError(f"{self.path}: not a complete MCAP shard (truncated or corrupt: {why})") from None
        if summary is None or S.META_FORMAT not in meta or S.META_SAMPLES not in meta:
            self._f.close()
            raise UserError(f"{self.path}: not a gesvla shard (no summary or no {S.META_SAMPLES} record; "
                            "truncated, or written by another tool)")
        fmt = meta[S.META_FORMAT]
        if fmt.get("format") != S.FORMAT or fmt.get("version") not in S.READABLE_VERSIONS:
            self._f.close()
            raise UserError(f"{self.path}: shard format {fmt.get('format')} v{fmt.get('version')}, "
                            f"this reader reads {S.FORMAT} {', '.join('v' + v for v in S.READABLE_VERSIONS)}")
        self.config_hash = fmt.get("config_hash", "")
        self.version = fmt["version"]
        self.summary = summary
        try:
            ranges = sorted((int(k), *map(int, v.split())) for k, v in meta[S.META_SAMPLES].items())
            if any(len(r) != 3 or r[0] < 0 or r[1] > r[2] for r in ranges):
                raise ValueError
        except ValueError:
            self._f.close()
            raise UserError(f"{self.path}: not a gesvla shard (its {S.META_SAMPLES} record does not map sample "
                            "indices to 'start end' times)") from None
        self.sample_indices = [i for i, _, _ in ranges]
        self._ranges = {i: (a, b) for i, a, b in ranges}

    def __len__(self) -> int:
        return len(self.sample_indices)

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def read(self, position: int) -> Sample:
        """The sample at a position in this shard (0 .. len-1)."""
        if not 0 <= position < len(self):
            raise IndexError(f"{self.path}: sample {position} out of range (shard holds {len(self)})")
        return self.read_index(self.sample_indices[position])

    def _range(self, sample_index: int) -> tuple[int, int]:
        if sample_index not in self._ranges:   # a manifest that lists samples its shard lacks
            held = self.sample_indices
            raise UserError(f"{self.path}: holds no sample {sample_index} (it holds "
                            f"{f'{min(held)}..{max(held)}' if held else 'none'}): the dataset's manifest "
                            "does not match this shard")
        return self._ranges[sample_index]

    def read_label(self, sample_index: int) -> dict:
        """The label of the sample with this global sample index, without decoding the rest."""
        start, end = self._range(sample_index)
        try:
            labels = [msg.data for _, _, msg in self._r.iter_messages(topics=[S.LABEL], starting_at=start,
                                                                        ending_at=end)]
        except _DAMAGED as e:
            raise UserError(f"{self.path}: sample {sample_index} cannot be read ({_why(e)})") from None
        return self._label(sample_index, labels)

    def _label(self, sample_index: int, messages: list[bytes]) -> dict:
        """The one label of a sample's time range, valid and of that sample; else one UserError.
        Every reader of a shard goes through here, so a label none of them can use (a missing
        field, a string fps, another sample's label in the range) is one line naming the shard,
        not a KeyError in whichever reader met it first."""
        where = f"{self.path}: sample {sample_index}"
        if not messages:
            raise UserError(f"{where} has no label message")
        if len(messages) > 1:
            raise UserError(f"{where}: its time range holds {len(messages)} labels (overlapping samples)")
        try:
            label = json.loads(messages[0])
        except (ValueError, RecursionError) as e:
            raise UserError(f"{where} cannot be read (its label is not JSON: {_why(e)})") from None
        problem = label_problem(label) or _label_frames_problem(label, sample_index)
        if problem is not None:
            raise UserError(f"{where}: {problem}")
        return label

    def read_index(self, sample_index: int) -> Sample:
        """The sample with this global sample index."""
        start, end = self._range(sample_index)
        labels, depth, video, keyframes = [], None, [], []
        lms: dict[int, dict] = {}
        try:
            for schema, channel, msg in self._r.iter_messages(starting_at=start, ending_at=end):
                topic = channel.topic
                if topic == S.LABEL:
                    labels.append(msg.data)
                elif topic == S.DEPTH:
                    depth = _read_depth(schema.name, msg.data)
                elif topic in (S.VIDEO, S.KEYFRAMES, S.LANDMARKS):
                    if topic == S.LANDMARKS:
                        d = json.loads(msg.data)
                        if not isinstance(d, dict) or not _count(d.get("frame")):
                            raise ValueError("a landmarks message names no frame")
                        lms[d["frame"]] = d
                    elif topic == S.VIDEO:
                        v = CompressedVideo()
                        v.ParseFromString(msg.data)
                        video.append((msg.log_time, v.data))
                    else:
                        img = CompressedImage()
                        img.ParseFromString(msg.data)
                        keyframes.append((msg.log_time, img.data))
        except _DAMAGED as e:
            raise UserError(f"{self.path}: sample {sample_index} cannot be read ({_why(e)})") from None
        label = self._label(sample_index, labels)
        where = f"{self.path}: sample {sample_index}"
        if depth is None:
            raise UserError(f"{where} has no depth message")
        fps, t0 = label["fps"], label["start_ns"]
        to_frame = lambda t: int(round((t - t0) * fps / 1e9))  # noqa: E731
        F = label["num_frames"]
        px = np.zeros((F, LM.COUNT, 2), np.float32)
        cam = np.zeros((F, LM.COUNT, 3), np.float32)
        vis = np.zeros((F, LM.COUNT), bool)
        for k in range(F):
            d = lms.get(k)
            if d is None:
                raise UserError(f"{where} lacks landmarks for frame {k}")
            try:   # exact shapes: one [u, v] had been spread over all 21 landmarks
                rows = [np.asarray(d[key], dtype) for key, dtype in (("pixels", np.float32), ("points", np.float32),
                                                                      ("visible", bool))]
                if [r.shape for r in rows] != [(LM.COUNT, 2), (LM.COUNT, 3), (LM.COUNT,)]:
                    raise ValueError
            except (KeyError, TypeError, ValueError):
                raise UserError(f"{where}: its landmarks of frame {k} are not {LM.COUNT} pixels, points and "
                                "visible flags") from None
            px[k], cam[k], vis[k] = rows
        return Sample(label, [(to_frame(t), b) for t, b in video], [(to_frame(t), b) for t, b in keyframes],
                      depth, px, cam, vis, where=where)


def split_totals(shards: list[dict]) -> dict:
    """A manifest's "splits" from its shard entries: samples, shards and bytes per split."""
    splits: dict[str, dict] = {}
    for sh in shards:
        sp = splits.setdefault(sh["split"], {"samples": 0, "shards": 0, "bytes": 0})
        sp["samples"] += sh["count"]
        sp["shards"] += 1
        sp["bytes"] += sh["bytes"]
    return splits


def read_manifest(root: str | Path) -> dict:
    if Path(root).is_file():
        raise UserError(f"{root}: a file, not a dataset folder (give the folder `gesdata generate` wrote)")
    if Path(root).exists() and not Path(root).is_dir():
        raise UserError(f"{root}: not a dataset folder or a shard (a pipe, socket or device)")
    path = Path(root) / S.MANIFEST
    try:
        m = json.loads(fileio.read_text(path))   # not a FIFO (blocked) or /dev/zero (read until memory ran out)
    except FileNotFoundError:
        raise UserError(f"{path}: no manifest (not a dataset folder made by `gesdata generate`)") from None
    except OSError as e:
        raise UserError(f"{path}: unreadable manifest ({e.strerror or e})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: unreadable manifest ({e})") from None
    except RecursionError:
        raise UserError(f"{path}: unreadable manifest (nested too deeply to read)") from None
    problem = manifest_problem(m)
    if problem:
        raise UserError(f"{path}: not a gesdata manifest ({problem})")
    return m


def manifest_problem(m) -> str | None:
    """What keeps a parsed manifest.json from being one `gesdata generate` wrote, or None."""
    if not isinstance(m, dict):
        return f"a JSON {type(m).__name__}, not an object"
    missing = [k for k in ("format", "version", "config_hash", "shards") if k not in m]
    if missing:
        return f"no {', '.join(missing)}"
    if m["format"] != S.FORMAT:
        return f"format {m['format']!r}, not {S.FORMAT!r}"
    if not isinstance(m["shards"], list) or not all(
            isinstance(sh, dict) and isinstance(sh.get("file"), str) and isinstance(sh.get("split"), str)
            and isinstance(sh.get("samples"), list) and _count(sh.get("count"))
            and _count(sh.get("bytes")) for sh in m["shards"]):
        return "its shard list is not a list of {file, split, samples, count, bytes}"
    files, held = set(), {}
    for sh in m["shards"]:
        if Path(sh["file"]).name != sh["file"] or sh["file"] in ("", ".", "..") or "\0" in sh["file"]:
            return f"shard {sh['file']!r} is not a file name in the dataset folder"
        if sh["split"] not in ("train", "val") or not all(_count(i) for i in sh["samples"]):
            return f"shard {sh['file']}: its split must be train or val and its samples whole numbers >= 0"
        # Listed twice, a shard or a sample is read twice: counted, scored and trained on twice.
        if sh["file"] in files:
            return f"shard {sh['file']} is listed twice"
        files.add(sh["file"])
        for i in sh["samples"]:
            if i in held:
                where = held[i] if held[i] == sh["file"] else f"{held[i]} and {sh['file']}"
                return f"sample {i} is listed twice (in {where})"
            held[i] = sh["file"]
    if not (_count(m["version"]) and 1 <= m["version"]):
        return f"version {m['version']!r} is no format version"
    if m["version"] > S.VERSION:
        return f"format version {m['version']}, newer than this gesdata's {S.VERSION}: update gesdata"
    for key in ("resume_from", "failures"):
        if key in m and not _count(m[key]):
            return f"{key} {m[key]!r} is not a whole number >= 0"
    if "failed_indices" in m and not (isinstance(m["failed_indices"], list) and all(map(_count, m["failed_indices"]))):
        return "failed_indices is not a list of whole numbers >= 0"
    for key in ("config", "failure_reasons", "failure_scenes", "splits"):
        if key in m and not isinstance(m[key], dict):
            return f"{key} is not an object"
    if "complete" in m and not isinstance(m["complete"], bool):
        return f"complete {m['complete']!r} is not true or false"
    if not isinstance(m["config_hash"], str):
        return f"config_hash {m['config_hash']!r} is not text"
    return None


def shard_mismatch(reader: ShardReader, entry: dict, config_hash: str) -> str | None:
    """How a shard differs from its manifest entry in what it was made with or holds, or None."""
    if reader.config_hash != config_hash:
        return f"made with config {reader.config_hash or '(none)'}, the dataset with {config_hash}"
    if sorted(reader.sample_indices) != sorted(entry["samples"]):
        held, listed = set(reader.sample_indices), set(entry["samples"])
        return (f"holds samples the manifest does not list ({_some(held - listed)}) and lacks samples it lists "
                f"({_some(listed - held)})")
    return None


def _some(indices: set, k: int = 5) -> str:
    first = sorted(indices)[:k]
    return "none" if not first else ", ".join(map(str, first)) + (", ..." if len(indices) > k else "")


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


class Dataset:
    """The samples of a dataset folder (or of one shard), optionally one split, in sample-index
    order: `ds[i]` is the i-th sample on disk, whose `label["sample_index"]` is i only where no
    index before it failed (failed indices leave no sample)."""

    def __init__(self, path: str | Path, split: str | None = None):
        self.root = Path(path)
        if split is not None and split not in ("train", "val"):
            raise UserError(f"split must be train or val, got {split!r}")
        if self.root.is_file():
            with ShardReader(self.root) as r:
                self._entries = [(self.root, i) for i in r.sample_indices]
            held = self.root.name.split("-")[0]          # generate names shards SPLIT-NNNNN.mcap
            if split is not None and held in ("train", "val") and held != split:
                raise UserError(f"{self.root}: a {held} shard, not {split}")
            self.manifest = None
        else:
            self.manifest = read_manifest(self.root)
            self._entries = []
            for sh in self.manifest["shards"]:
                if split is not None and sh["split"] != split:
                    continue
                self._entries += [(self.root / sh["file"], i) for i in sh["samples"]]
            self._entries.sort(key=lambda e: e[1])  # dataset order is sample-index order
        self._readers: dict[Path, ShardReader] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def _at(self, i: int) -> tuple[ShardReader, int]:
        """The open reader of the i-th sample's shard, and the sample's index."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.root}: sample {i} out of range ({len(self)} samples)")
        path, index = self._entries[i]
        if path not in self._readers:
            self._readers[path] = ShardReader(path)
        return self._readers[path], index

    def __getitem__(self, i: int) -> Sample:
        reader, index = self._at(i)
        return reader.read_index(index)

    def label(self, i: int) -> dict:
        """The i-th sample's label alone (a summary over many samples need not decode them)."""
        reader, index = self._at(i)
        return reader.read_label(index)

    @property
    def version(self) -> str:
        """The format version: the manifest's, or the shard's for a shard on its own."""
        if self.manifest is not None:
            return str(self.manifest["version"])
        with ShardReader(self.root) as r:
            return r.version

    @property
    def shard_paths(self) -> list[Path]:
        return sorted({p for p, _ in self._entries})

    def close(self) -> None:
        for r in self._readers.values():
            r.close()
        self._readers.clear()


def read_sample(path: str | Path, index: int, split: str | None = None) -> Sample:
    """The index-th sample (a position, see `Dataset`) of a dataset folder or shard file, read
    by MCAP index, not a scan."""
    ds = Dataset(path, split)
    try:
        return ds[index]
    finally:
        ds.close()
