"""The CLIs in a real subprocess: for what CliRunner cannot show (signals, worker processes'
own stderr)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _command(app: str, args: list) -> list[str]:
    argv = [app] + [str(a) for a in args]
    return [sys.executable, "-c", f"import sys; sys.argv = {argv!r}; from cli import {app}; {app}()"]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def run_cli(app: str, args: list, timeout: float = 300) -> subprocess.CompletedProcess:
    """`app` ("gesdata" or "gestrain") with `args`, to the end; stdout and stderr captured."""
    return subprocess.run(_command(app, args), capture_output=True, text=True, timeout=timeout, env=_env())


def interrupt_cli(app: str, args: list, ready, timeout: float = 180) -> tuple[int, str]:
    """Start `app args`, wait until `ready()` is true, send one SIGINT; its exit code and stderr."""
    proc = subprocess.Popen(_command(app, args), stderr=subprocess.PIPE, text=True, env=_env())
    try:
        deadline = time.time() + timeout
        while time.time() < deadline and proc.poll() is None and not ready():
            time.sleep(0.02)
        assert proc.poll() is None, f"{app} ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=timeout)
    finally:
        proc.kill()
    return proc.returncode, err
