"""Errors that are the user's to fix: the CLI prints them as one line and exits non-zero."""
from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """Bad input or an impossible request. The message names the file and the problem."""


class SceneError(UserError):
    """A scene that cannot be used. Generation skips it (with a warning) when others are fine."""


def writable_folder(out: str | Path, what: str) -> Path:
    """`out`, created if need be, once a file could be written in it; else "OUT: WHAT (reason)"."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UserError(f"{out}: {what} ({e.strerror})") from None
    return out
