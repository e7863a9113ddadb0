"""A minimal OpenEXR reader for depth maps: single-part scanline files, NONE/ZIPS/ZIP compression.

Why our own: OpenCV's PyPI wheels are built without OpenEXR (5.1.0 reports `OpenEXR: NO`), and
no EXR package is among the project's dependencies. Depth from RealSense tools and ClearGrasp is
ZIP-compressed scanline EXR, a subset small enough to decode here with zlib and numpy. Anything
else (PIZ, DWA, tiled, multi-part, deep) raises `ValueError` that says so, and `scenes` turns it
into a one-line error advising .npy or 16-bit PNG instead.

Format reference: "Technical Introduction to OpenEXR" and "OpenEXR File Layout" (openexr.com).
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

MAGIC = 20000630
_PIXEL_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}  # UINT, HALF, FLOAT
_COMPRESSIONS = ("NONE", "RLE", "ZIPS", "ZIP", "PIZ", "PXR24", "B44", "B44A", "DWAA", "DWAB",
                 "HTJ2K256", "HTJ2K32")
_LINES_PER_CHUNK = {"NONE": 1, "ZIPS": 1, "ZIP": 16}  # the compressions this reader decodes
# Version-field flags that change the file layout beyond one part of scanlines.
_TILED, _DEEP, _MULTIPART = 0x200, 0x800, 0x1000


def read_exr(path: str | Path) -> np.ndarray:
    """All channels of a scanline EXR as float32 H×W×C, channels in the file's (alphabetical) order.

    For an RGB file that order is B, G, R, the same as `cv2.imread` gives. Raises `ValueError`
    (and `OSError` when the file cannot be read) with a message fit to show the user.
    """
    data = Path(path).read_bytes()
    try:
        return _decode(data)
    except (struct.error, zlib.error, IndexError) as e:
        raise ValueError(f"truncated or corrupt EXR file ({e})") from None


def _decode(data: bytes) -> np.ndarray:
    if len(data) < 8 or struct.unpack_from("<i", data)[0] != MAGIC:
        raise ValueError("not an OpenEXR file")
    flags = struct.unpack_from("<i", data, 4)[0]
    if flags & (_TILED | _DEEP | _MULTIPART):
        raise ValueError("tiled, deep and multi-part EXR files are not supported, only scanline")
    header, pos = _header(data, 8)
    channels = _channels(header["channels"])
    code = header["compression"][0]
    compression = _COMPRESSIONS[code] if code < len(_COMPRESSIONS) else f"number {code}"
    if compression not in _LINES_PER_CHUNK:
        raise ValueError(f"EXR compression {compression} is not supported "
                         f"(supported: {', '.join(_LINES_PER_CHUNK)})")
    x0, y0, x1, y1 = struct.unpack("<4i", header["dataWindow"])
    width, height = x1 - x0 + 1, y1 - y0 + 1
    line_bytes = [width * dtype.itemsize for _, dtype in channels]
    lines_per_chunk = _LINES_PER_CHUNK[compression]
    n_chunks = -(-height // lines_per_chunk)
    offsets = struct.unpack_from(f"<{n_chunks}Q", data, pos)

    out = np.zeros((height, width, len(channels)), np.float32)
    for offset in offsets:
        y, size = struct.unpack_from("<ii", data, offset)
        row = y - y0
        lines = min(lines_per_chunk, height - row)
        expected = lines * sum(line_bytes)
        raw = data[offset + 8: offset + 8 + size]
        # A chunk that would not shrink is stored uncompressed, whatever the file's compression.
        if compression != "NONE" and size < expected:
            raw = _unzip(raw, expected)
        block = np.frombuffer(raw, np.uint8, count=expected).reshape(lines, -1)
        start = 0
        for c, ((_, dtype), nbytes) in enumerate(zip(channels, line_bytes)):
            values = np.ascontiguousarray(block[:, start:start + nbytes]).view(dtype)
            out[row:row + lines, :, c] = values
            start += nbytes
    return out


def _header(data: bytes, pos: int) -> tuple[dict[str, bytes], int]:
    """Attributes as name -> raw value, and the offset just past the header."""
    attrs = {}
    while True:
        name, pos = _cstring(data, pos)
        if not name:
            break
        _, pos = _cstring(data, pos)  # the attribute's type name; the value's layout follows the name
        size = struct.unpack_from("<i", data, pos)[0]
        attrs[name] = data[pos + 4: pos + 4 + size]
        pos += 4 + size
    for required in ("channels", "compression", "dataWindow"):
        if required not in attrs:
            raise ValueError(f"EXR header has no {required} attribute")
    return attrs, pos


def _channels(chlist: bytes) -> list[tuple[str, np.dtype]]:
    """A chlist value: per channel, a name, then pixel type, pLinear + 3 reserved bytes, x/y sampling."""
    channels, pos = [], 0
    while True:
        name, pos = _cstring(chlist, pos)
        if not name:
            return channels
        pixel_type, _, x_sampling, y_sampling = struct.unpack_from("<iiii", chlist, pos)
        pos += 16
        if (x_sampling, y_sampling) != (1, 1):
            raise ValueError(f"EXR channel {name} is subsampled, which is not supported")
        if pixel_type not in _PIXEL_TYPES:
            raise ValueError(f"EXR channel {name} has unknown pixel type {pixel_type}")
        channels.append((name, _PIXEL_TYPES[pixel_type]))


def _cstring(data: bytes, pos: int) -> tuple[str, int]:
    end = data.find(b"\0", pos)
    if end < 0:
        raise ValueError("truncated EXR header")
    return data[pos:end].decode("latin-1"), end + 1


def _unzip(raw: bytes, size: int) -> bytes:
    """Undo ZIP(S) compression: inflate, undo the byte-delta predictor, then the byte interleave.

    The encoder splits the bytes into even- and odd-indexed halves and stores each byte as
    (b[i] - b[i-1] + 128) mod 256, so the decoder cumulates and re-interleaves.
    """
    t = np.frombuffer(zlib.decompress(raw), np.uint8).astype(np.int64)
    if t.size != size:
        raise ValueError(f"EXR chunk inflates to {t.size} bytes, expected {size}")
    t[1:] -= 128
    t = np.cumsum(t) % 256
    out = np.empty(size, np.uint8)
    half = (size + 1) // 2
    out[0::2] = t[:half]
    out[1::2] = t[half:]
    return out.tobytes()
