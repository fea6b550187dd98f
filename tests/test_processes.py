"""fusion_data.processes: workers die with their parent, SIGTERM raises as Ctrl-C, stopping waits for the end."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from buildruns import children, wait_gone

from fusion_data.processes import sigterm_raises, stop_processes, worker_start

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal and /proc: Linux only")

_POOL = textwrap.dedent("""
    import os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing
    from fusion_data.processes import worker_start
    pool = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("fork"), initializer=worker_start,
                               initargs=(os.getpid(),))
    pids = set()
    while len(pids) < 2:
        pids.add(pool.submit(os.getpid).result())
    futures = [pool.submit(time.sleep, 60) for _ in range(2)]
    print(" ".join(map(str, sorted(pids))), flush=True)
    time.sleep(60)
""")


@linux
def test_workers_die_with_their_parent():
    parent = subprocess.Popen([sys.executable, "-c", _POOL], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert len(workers) == 2 and set(workers) <= set(children(parent.pid))
    parent.kill()  # SIGKILL, as the OOM killer would: no chance to clean up
    parent.wait()
    assert wait_gone(workers) == []


@linux
def test_a_worker_whose_parent_is_already_gone_ends_at_once():
    ctx = multiprocessing.get_context("fork")
    orphan = ctx.Process(target=worker_start, args=(os.getpid() + 1_000_000,))  # "started by" another process
    orphan.start()
    orphan.join(10)
    assert orphan.exitcode == 1
    worker = ctx.Process(target=worker_start, args=(os.getpid(),))
    worker.start()
    worker.join(10)
    assert worker.exitcode == 0


def _sleep_ignoring_sigterm() -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    time.sleep(60)


def test_stop_processes_terminates_then_kills_what_does_not_end():
    ctx = multiprocessing.get_context("fork")
    polite = ctx.Process(target=time.sleep, args=(60,))  # SIGTERM ends it
    stubborn = ctx.Process(target=_sleep_ignoring_sigterm)
    polite.start()
    stubborn.start()
    time.sleep(0.3)  # let the stubborn one install its handler
    stop_processes([polite, stubborn], grace_s=1.0)
    assert polite.exitcode == -signal.SIGTERM
    assert stubborn.exitcode == -signal.SIGKILL


def test_stop_processes_without_grace_kills_at_once():
    proc = multiprocessing.get_context("fork").Process(target=time.sleep, args=(60,))
    proc.start()
    stop_processes([proc])
    assert proc.exitcode == -signal.SIGKILL


def test_sigterm_raises_keyboard_interrupt_inside_and_restores_the_handler():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"), sigterm_raises():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises before this ends
    assert signal.getsignal(signal.SIGTERM) is before


def test_interrupts_deferred_delivers_a_ctrl_c_when_the_block_ends():
    from fusion_data.processes import interrupts_deferred

    done = []
    with pytest.raises(KeyboardInterrupt), interrupts_deferred():
        signal.raise_signal(signal.SIGINT)
        time.sleep(0.01)  # the handler has run by now: it must only have taken note
        done.append("block")
    assert done == ["block"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_interrupts_deferred_restores_handlers_and_nests():
    from fusion_data.processes import interrupts_deferred

    before = signal.getsignal(signal.SIGTERM)
    with interrupts_deferred():
        with interrupts_deferred():
            pass
        inner_handler = signal.getsignal(signal.SIGINT)
    assert inner_handler is not signal.default_int_handler  # the inner block left the outer one's recorder
    assert signal.getsignal(signal.SIGTERM) is before


def test_sigterm_in_a_deferred_block_raises_as_ctrl_c_after_it():
    from fusion_data.processes import interrupts_deferred

    with sigterm_raises(), pytest.raises(KeyboardInterrupt, match="SIGTERM"), interrupts_deferred():
        signal.raise_signal(signal.SIGTERM)
        time.sleep(0.01)


def test_a_second_signal_in_a_deferred_block_stops_at_once_and_an_ignored_one_stays_ignored():
    from fusion_data.processes import interrupts_deferred

    reached = []
    with pytest.raises(KeyboardInterrupt, match="SIGINT"), interrupts_deferred():
        signal.raise_signal(signal.SIGINT)
        time.sleep(0.01)
        reached.append("after the first")
        signal.raise_signal(signal.SIGINT)  # the user insists
        time.sleep(0.01)
        reached.append("after the second")
    assert reached == ["after the first"]
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with interrupts_deferred():
            assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)
            time.sleep(0.01)
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN  # nothing raised, nothing changed
    finally:
        signal.signal(signal.SIGINT, previous)


def _square_or_fail(x: int) -> int:
    if x < 0:
        raise ValueError(f"negative: {x}")
    time.sleep(0.05 * (x % 3))  # results come back out of order
    return x * x


@pytest.mark.parametrize("fork", [True, False])
def test_run_in_workers_returns_results_in_call_order_and_says_each(fork):
    from functools import partial

    from fusion_data.processes import run_in_workers

    seen: list[tuple[int, int]] = []
    calls = [partial(_square_or_fail, x) for x in range(7)]
    assert run_in_workers(calls, 2, lambda i, r: seen.append((i, r)), fork=fork) == [x * x for x in range(7)]
    assert sorted(seen) == [(x, x * x) for x in range(7)]
    assert run_in_workers(calls[:1], 2) == [0] and run_in_workers(calls, 1) == [x * x for x in range(7)]


def test_run_in_workers_raises_the_first_failure_and_leaves_no_worker():
    from functools import partial

    from fusion_data.processes import run_in_workers

    before = set(multiprocessing.active_children())
    with pytest.raises(ValueError, match="negative: -1"):
        run_in_workers([partial(time.sleep, 30), partial(_square_or_fail, -1), partial(time.sleep, 30)], 2)
    assert not set(multiprocessing.active_children()) - before
