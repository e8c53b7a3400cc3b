"""The daemon's worker processes: background work, below the loop's share of the CPUs."""

from __future__ import annotations

import os

from fo_firmware_host.daemon.workers import WORKER_NICE, start_pool


def test_workers_run_niced_below_the_loop() -> None:
    pool = start_pool()
    try:
        nice = pool.submit(os.nice, 0).result(timeout=60)
    finally:
        pool.shutdown()
    assert nice == min(os.nice(0) + WORKER_NICE, 19)
