"""Errors that are the user's to fix: the CLI prints them as one line and exits non-zero."""
from __future__ import annotations

import os
import sys
import threading
from contextlib import contextmanager
from pathlib import Path


class UserError(Exception):
    """Bad input or an impossible request. The message names the file and the problem."""


class Interrupted(UserError):
    """A stop at once (a second Ctrl-C): one line, and the exit code of an interrupted program."""

    exit_code = 130


class SceneError(UserError):
    """A scene that cannot be used. Generation skips it (with a warning) when others are fine."""


def writable_folder(out: str | Path, what: str) -> Path:
    """`out`, created if need be, once a file could be written in it; else "OUT: WHAT (reason)"."""
    out = Path(out)
    if out.exists() and not out.is_dir():   # mkdir said only "(File exists)"
        kind = "a file" if out.is_file() else "a pipe, socket or device"
        raise UserError(f"{out}: {what} (it is {kind}, not a folder)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UserError(f"{out}: {what} ({e.strerror})") from None
    return out


def suffix_said(path: str | Path) -> str:
    """A file name's extension as an error line says it: ".txt", or "a name with no extension"."""
    return Path(path).suffix or "a name with no extension"


def only_replacing(out: Path, ours, kind: str) -> None:
    """An output that replaces a file already at `out` only if `ours(out)` says it is of its own
    kind ("a keypoints file"): a dataset's manifest.json given as the name had been replaced."""
    if out.exists() and not ours(out):
        raise UserError(f"{out}: exists and is not {kind}; give another name (it is never replaced)")


def writable_parent(out: str | Path, what: str) -> Path:
    """`out` once the nearest of its folders that exists takes a file (nothing is made yet); else
    one line, before any work is done: "OUT: cannot write WHAT there: F is a file, not a folder"."""
    out = Path(out)
    folder = out.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise UserError(f"{out}: cannot write {what} there: {folder} is a file, not a folder")
    writable_folder(folder, f"cannot write {out.name} here")
    return out


_QUIET = threading.RLock()
_quiet_depth = 0


@contextmanager
def quiet_native_stderr():
    """Silence what native code writes to fd 2 while it runs, so a command prints its one line:
    MediaPipe's TFLite and absl notices on every graph start, libpng's own 'PNG input buffer is
    incomplete' before OpenCV returns nothing for a cut-off PNG. No environment variable turns
    them off; what the error means is said by the caller. fd 2 is the process's: one thread at a
    time redirects it (two interleaved could leave it on /dev/null), and a nested use does not
    redirect again."""
    global _quiet_depth
    with _QUIET:
        if _quiet_depth:
            _quiet_depth += 1
            try:
                yield
            finally:
                _quiet_depth -= 1
            return
        sys.stderr.flush()
        saved = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, 2)
            _quiet_depth = 1
            yield
        finally:
            _quiet_depth = 0
            os.dup2(saved, 2)
            os.close(saved)
            os.close(devnull)
