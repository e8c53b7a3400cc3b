"""The daemon's worker processes: background work, below the loop's share of the CPUs."""

from __future__ import annotations

import os
import threading
import time

from fo_firmware_host.daemon.workers import WORKER_NICE, PipeWorker, start_pool


def test_workers_run_niced_below_the_loop() -> None:
    pool = start_pool()
    try:
        nice = pool.submit(os.nice, 0).result(timeout=60)
    finally:
        pool.shutdown()
    assert nice == min(os.nice(0) + WORKER_NICE, 19)


def _fail() -> None:
    raise ValueError("no pose")


async def test_pipe_worker_answers_niced_and_never_waits() -> None:
    worker = PipeWorker()
    try:
        assert await worker.call(os.nice, 0) == min(os.nice(0) + WORKER_NICE, 19)
        assert worker.result() is None  # nothing sent: no answer, no wait
        worker.submit(_fail)
        deadline = time.monotonic() + 60
        while (answer := worker.result()) is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert answer is not None and not answer[0] and isinstance(answer[1], ValueError)
    finally:
        worker.close()
    assert not worker.process.is_alive()


def test_pipe_worker_adds_no_thread_to_the_daemon() -> None:
    before = threading.active_count()
    worker = PipeWorker()
    try:
        worker.submit(os.getpid)
        deadline = time.monotonic() + 60
        while worker.result() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert threading.active_count() == before  # a process pool adds two
    finally:
        worker.close()
