"""The CLIs in a real subprocess: for what CliRunner cannot show (signals, worker processes'
own stderr)."""
from __future__ import annotations

import contextlib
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


def interrupt_cli(app: str, args: list, ready, timeout: float = 180, sig=signal.SIGINT,
                  seen: list | None = None, group: bool = False) -> tuple[int, str]:
    """Start `app args`, wait until `ready()` is true, send one `sig`; its exit code and stderr.
    `seen` gets the pids of its pool workers (`pool_workers`) at that moment. With `group`, the
    app runs in a process group of its own and `sig` goes to all of it, as `timeout`, a batch
    scheduler or a terminal's Ctrl-C sends it."""
    proc = subprocess.Popen(_command(app, args), stderr=subprocess.PIPE, text=True, env=_env(),
                            start_new_session=group)
    try:
        deadline = time.time() + timeout
        while time.time() < deadline and proc.poll() is None and not ready():
            time.sleep(0.02)
        assert proc.poll() is None, f"{app} ended before it could be interrupted"
        if seen is not None:
            seen += pool_workers(children(proc.pid))
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=timeout)
    finally:
        proc.kill()
    return proc.returncode, err


def children(pid: int) -> list[int]:
    """The live child processes of `pid` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def pool_workers(pids: list[int]) -> list[int]:
    """Those of `pids` that are multiprocessing spawn workers (not its resource tracker)."""
    out = []
    for pid in pids:
        try:
            if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                out.append(pid)
        except OSError:
            pass
    return out


def alive(pid: int) -> bool:
    """Whether `pid` is a process that has not ended (a zombie has)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@contextlib.contextmanager
def fails_if_it_blocks(seconds=20):
    """A FIFO read that blocks fails the test instead of hanging the suite."""
    def stop(*_):
        raise TimeoutError(f"blocked for {seconds} s")
    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
