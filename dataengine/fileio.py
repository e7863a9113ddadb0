"""A user's files in and out: regular files only, images through bytes, writes all or nothing.

- A FIFO or a device given where a file belongs would block a read forever (a FIFO with no
  writer) or never end (`/dev/zero`): `open_regular` refuses both before reading a byte.
- OpenCV's `imread` and `imwrite` take the path as a C string: one that is not valid UTF-8 (a
  Linux file name may hold any bytes) crashes the process (a segfault in OpenCV 5.1), a failed
  write says nothing of why, and libpng prints its own lines. Images go through bytes here, so
  Python opens the file and an OSError names the reason.
- `write_atomic` writes beside the target, syncs it to the disk and renames, so a full disk, a
  process that dies or a power cut never leaves a half-written file that looks valid, and an
  earlier good file stays until the new one is whole.
"""
from __future__ import annotations

import errno
import json
import os
import stat
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

from dataengine.errors import quiet_native_stderr


def open_regular(path: str | Path) -> BinaryIO:
    """`open(path, "rb")` for a regular file; IsADirectoryError for a folder, OSError (EINVAL,
    "not a regular file ...") for a FIFO, socket or device."""
    # O_NONBLOCK: opening a FIFO with no writer blocks otherwise (it changes nothing for a file).
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except ValueError:   # a NUL byte in the name (from a file's own text: a URI, a mask name)
        raise OSError(errno.EINVAL, "a NUL byte in the file name", str(path)) from None
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
        if not stat.S_ISREG(mode):
            raise OSError(errno.EINVAL, "not a regular file (a pipe, socket or device)", str(path))
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_bytes(path: str | Path) -> bytes:
    with open_regular(path) as f:
        return f.read()


def read_text(path: str | Path, encoding: str = "utf-8") -> str:
    """The file's text (UnicodeDecodeError for one that is not in `encoding`)."""
    return read_bytes(path).decode(encoding)


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write to a hidden temporary name in the same folder (made if need be), flush it to the disk,
    then rename: a process that dies, a disk that fills or a power cut leaves the old file or the
    new one, never one cut short or empty (a power cut: on Linux; macOS's fsync leaves the drive's
    own cache unflushed). A link at `path` is replaced by the file, not written through, as
    `sed -i` does: a file shared through a link is never changed from here."""
    path = Path(path)
    if "\0" in str(path):
        raise OSError(errno.EINVAL, "a NUL byte in the file name", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())    # else the rename can reach the disk before the data (ext4, XFS)
        os.replace(tmp, path)
        fsync_folder(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


# A folder that cannot be synced: one the user may write into but not read (mode -wx; also any
# folder on Windows), and filesystems without a folder sync (some network and FUSE ones).
_NO_FOLDER_SYNC = (errno.EACCES, errno.EPERM, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EISDIR)


def fsync_folder(folder: str | Path) -> None:
    """Make a rename or a new file in `folder` durable (its entry is the folder's data). It runs
    after the rename, when the file is whole at its name: where the folder cannot be synced
    (`_NO_FOLDER_SYNC`), the name is as durable as the filesystem makes it and the write stands (it
    was refused with "cannot write" though the file was there). An I/O error still raises."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError as e:
        if e.errno in _NO_FOLDER_SYNC:
            return
        raise
    try:
        os.fsync(fd)
    except OSError as e:
        if e.errno not in _NO_FOLDER_SYNC:
            raise
    finally:
        os.close(fd)


def json_there(path: str | Path):
    """The JSON document in a file already at `path`, or None where there is none or it is not
    JSON: for an output that replaces only a file of its own kind (never a dataset's manifest)."""
    try:
        return json.loads(read_text(path))
    except (OSError, ValueError, RecursionError):
        return None


class BadImage(ValueError):
    """Bytes that OpenCV does not decode to an image (empty, cut short, corrupt, a header past
    OpenCV's pixel limit, or a format it does not read)."""


def decode_image(data: bytes, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """An image's bytes decoded as OpenCV decodes a file (BGR for colour; EXIF not applied)."""
    img = None
    if data:
        try:
            with quiet_native_stderr():   # libpng's own line for a cut-off file: BadImage says it
                img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        except cv2.error:                 # e.g. a header of 65535x65535 (CV_IO_MAX_IMAGE_PIXELS)
            img = None
    if img is None or img.size == 0:
        raise BadImage("not a readable image (empty, corrupt, too large or an unsupported format)")
    return img


def read_image(path: str | Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """`cv2.imread` that never crashes: OSError where the file cannot be read, BadImage where
    it does not decode."""
    return decode_image(read_bytes(path), flags)


def write_image(path: str | Path, bgr: np.ndarray, params: tuple = ()) -> None:
    """`cv2.imwrite` all or nothing, in the format the suffix names; OSError with its reason
    (a full disk says so), ValueError for a suffix or array OpenCV cannot encode."""
    path = Path(path)
    try:
        ok, buf = cv2.imencode(path.suffix.lower(), bgr, list(params))
    except cv2.error:
        ok = False
    if not ok:
        raise ValueError(f"OpenCV cannot encode a {bgr.dtype} {bgr.shape} array as {path.suffix or 'an image'}")
    write_atomic(path, buf.tobytes())
