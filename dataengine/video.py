"""H.264 in and out (FFmpeg's libx264 through PyAV), on I420 frames shared with OpenCV.

OpenCV's RGB<->I420 conversion is BT.601 limited range, the same as decoders assume, so colours
survive the round trip.
"""
from __future__ import annotations

import fractions

import av
import cv2
import numpy as np


# The stream says what it is: BT.601 primaries, transfer and matrix, limited range (the VUI). An
# untagged stream leaves it to the player, and browsers, VLC and QuickTime take a 720p one for
# BT.709: decoded so, a built-in scene's frame is off by up to 19 grey levels (mean 1.8).
BT601_VUI = "colorprim=smpte170m:transfer=smpte170m:colormatrix=smpte170m:range=tv"


def rgb_to_i420(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420)


def i420_planes(buf: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Y (h, w), U and V (h/2, w/2) views into an I420 buffer as OpenCV lays it out."""
    flat = buf.reshape(-1)
    q = (h // 2) * (w // 2)
    return (flat[: h * w].reshape(h, w), flat[h * w: h * w + q].reshape(h // 2, w // 2),
            flat[h * w + q: h * w + 2 * q].reshape(h // 2, w // 2))


class I420Frame:
    """A full I420 frame over a fixed background that takes window updates in place.

    Only the hand's window changes from frame to frame, so converting just that window costs a
    fraction of converting the whole frame. The planes are the encoder's own input frame, so
    nothing is copied per frame either (x264 copies its input while encoding, so reuse is safe).
    Windows start at even pixels (4:2:0 chroma).
    """

    def __init__(self, background_rgb: np.ndarray):
        self.h, self.w = background_rgb.shape[:2]
        self._bg = i420_planes(rgb_to_i420(background_rgb), self.h, self.w)
        self.av_frame = av.VideoFrame(self.w, self.h, "yuv420p")
        self._dst = tuple(
            np.frombuffer(p, np.uint8).reshape(p.height, p.line_size)[:, : p.width] for p in self.av_frame.planes)
        for dst, src in zip(self._dst, self._bg):
            dst[:] = src

    def reset(self, x0: int, y0: int, w: int, h: int) -> None:
        """Restore a window to the background."""
        for scale, (dst, src) in zip((1, 2, 2), zip(self._dst, self._bg)):
            win = (slice(y0 // scale, (y0 + h) // scale), slice(x0 // scale, (x0 + w) // scale))
            dst[win] = src[win]

    def paste(self, x0: int, y0: int, rgb: np.ndarray) -> None:
        """Write an RGB window (even size) at (x0, y0)."""
        h, w = rgb.shape[:2]
        for scale, (dst, src) in zip((1, 2, 2), zip(self._dst, i420_planes(rgb_to_i420(rgb), h, w))):
            dst[y0 // scale:(y0 + h) // scale, x0 // scale:(x0 + w) // scale] = src

    def rgb(self) -> np.ndarray:
        """The current frame as RGB (for checks and pictures, not the hot path)."""
        y, u, v = self._dst
        return cv2.cvtColor(np.concatenate([y.reshape(-1), u.reshape(-1), v.reshape(-1)]).reshape(-1, self.w),
                            cv2.COLOR_YUV2RGB_I420)


class H264Encoder:
    """One encoder per video: the first packet is an IDR frame with SPS/PPS (Annex B)."""

    def __init__(self, width: int, height: int, fps: int, qp: int = 21, preset: str = "ultrafast"):
        cc = av.CodecContext.create("libx264", "w")
        cc.width, cc.height = width, height
        cc.pix_fmt = "yuv420p"
        cc.time_base = fractions.Fraction(1, fps)
        # zerolatency: one packet out per frame in; keyint beyond any sample: only the first is IDR.
        cc.options = {"preset": preset, "qp": str(qp), "tune": "zerolatency",
                      "x264-params": "keyint=100000:min-keyint=100000:scenecut=0:" + BT601_VUI}
        cc.thread_count = 1  # workers are processes; threads would only contend
        self._cc = cc

    def encode(self, frame: av.VideoFrame, pts: int) -> list[tuple[int, bytes]]:
        frame.pts = pts
        return [(int(p.pts), bytes(p)) for p in self._cc.encode(frame)]

    def flush(self) -> list[tuple[int, bytes]]:
        return [(int(p.pts), bytes(p)) for p in self._cc.encode(None)]


def decode_h264(packets: list[bytes]) -> list[np.ndarray]:
    """Decode a sample's packets (in order) into RGB frames."""
    cc = av.CodecContext.create("h264", "r")
    frames = []
    for data in packets:
        for f in cc.decode(av.Packet(data)):
            frames.append(f.to_ndarray(format="yuv420p"))
    for f in cc.decode(None):
        frames.append(f.to_ndarray(format="yuv420p"))
    return [cv2.cvtColor(f, cv2.COLOR_YUV2RGB_I420) for f in frames]
