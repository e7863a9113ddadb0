"""Progress bars on long work: the rate and ETA a user reads are the run's own."""
from dataengine.progress import RateColumn, RemainingColumn, progress_bar


def test_rate_and_eta_hold_when_results_arrive_in_bursts():
    """generate gets a whole scene block of samples at once; rich's windowed speed then read
    ~50 samples/s on a 1.6 samples/s run. The bar shows the mean since the start, counting
    only this run's work (a resumed run starts at what is already on disk)."""
    now = [0.0]
    bar = progress_bar("samples")
    bar.get_time = lambda: now[0]
    task = bar.add_task("generating", total=1000, completed=100, resumed_from=100)
    state = bar.tasks[0]
    assert str(RateColumn("samples").render(state)) == "-- samples/s"
    for t, done in ((10.0, 108), (10.01, 116)):     # two bursts of 8
        now[0] = t
        bar.update(task, completed=done)
    assert str(RateColumn("samples").render(state)) == "1.60 samples/s"
    assert str(RemainingColumn().render(state)) == "0:09:13"   # 884 samples at 16 / 10.01 s


def test_the_rate_stays_put_once_the_work_is_done():
    """Shards close and checkpoints save inside the live bar, after the last unit: rich's elapsed
    time runs on until the bar stops, so the last rate shown must come from the finishing time."""
    now = [0.0]
    bar = progress_bar("samples")
    bar.get_time = lambda: now[0]
    task = bar.add_task("generating", total=10)
    now[0] = 10.0
    bar.update(task, completed=10)
    now[0] = 40.0
    assert str(RateColumn("samples").render(bar.tasks[0])) == "1.00 samples/s"


def test_without_a_terminal_progress_is_a_plain_line_now_and_then_on_stderr(capsys, monkeypatch):
    """In a log file (a batch job) rich drew nothing until the end, then one bar, on stdout, in
    the middle of the report."""
    import dataengine.progress as P
    monkeypatch.setattr(P, "LOG_EVERY_S", 0.0)
    now = [0.0]
    with progress_bar("samples") as bar:      # pytest's captured stderr is no terminal
        bar.get_time = lambda: now[0]
        task = bar.add_task("generating", total=100)
        now[0] = 10.0
        bar.update(task, completed=20)
        now[0] = 20.0
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert out == "" and "generating: 20/100 (20.0 %), 2.00 samples/s, elapsed 0:00:10, ETA 0:00:40" in lines, err
    assert all("━" not in line for line in lines)     # no bar drawn into the log


def _worker(stopping, ready):
    import time
    from dataengine.progress import ignore_interrupts
    ignore_interrupts(stopping=stopping)
    ready.set()
    time.sleep(30)


def test_a_worker_outlives_a_sigterm_its_parent_stops_on_and_not_one_alone():
    """`timeout` and batch schedulers send SIGTERM to the whole process group: a worker that died
    of it broke its parent's stop (a trainer saved no checkpoint; generate blamed the OOM killer).
    A SIGTERM that comes as the parent stops (the shared flag set) is ignored; one that comes alone
    (the pool ending its workers after one died) still ends the worker."""
    import multiprocessing as mp
    import os
    import signal
    from dataengine.progress import STOP_WAIT_S
    ctx = mp.get_context("spawn")
    for stopping_value, survives in ((1, True), (0, False)):
        stopping, ready = ctx.Value("b", stopping_value), ctx.Event()
        p = ctx.Process(target=_worker, args=(stopping, ready), daemon=True)
        p.start()
        try:
            assert ready.wait(60)
            os.kill(p.pid, signal.SIGTERM)
            p.join(STOP_WAIT_S + 2.0)
            assert p.is_alive() == survives, stopping_value
            if not survives:
                assert p.exitcode == -signal.SIGTERM
        finally:
            p.kill()
            p.join()
