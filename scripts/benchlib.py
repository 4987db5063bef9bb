"""What the benchmark scripts share: load averages, the clocks, thread and clock set-up."""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "thread": time.thread_time}


def load() -> list[float]:
    """1/5/15-minute load averages."""
    return [round(x, 2) for x in os.getloadavg()]


def set_threads_and_clock(ap: argparse.ArgumentParser, threads: int, clock: str) -> Callable[[], float]:
    """``torch.set_num_threads(threads)`` (0: torch's default); the clock named ``clock``.

    ``thread`` measures the calling thread's CPU time, which only means the step's time
    with one torch thread: refused (``ap.error``) otherwise.
    """
    import torch

    if threads:
        torch.set_num_threads(threads)
    if clock == "thread" and torch.get_num_threads() != 1:
        ap.error("--clock thread measures one thread's CPU time: use it with --threads 1")
    return CLOCKS[clock]


def machine(device=None) -> dict:
    """What every benchmark JSON records about where it ran: CPU model, ISA, CPU kind and the
    choices :mod:`p2v.cpu` makes for it, cores, torch threads, torch version, load averages."""
    from p2v.cpu import describe

    return {**describe(device), "load": load()}
