"""Per-phase CPU-time accounting of the renderer (``scripts/bench_render.py`` reads it).

Disabled by default (a phase then costs one attribute test). :func:`collect` turns it on
for a block and returns the CPU seconds spent in each named phase, exclusive of the phases
nested inside it::

    with collect() as times:
        render_r2n2_object(...)
    print(times)  # {"texture": 0.41, "primary rays": 0.22, ...}
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Iterator

_times: defaultdict[str, float] | None = None
_stack: list[float] = []  # CPU time of the phases nested in each open phase


@contextmanager
def phase(name: str) -> Iterator[None]:
    """Charge the CPU time of the block to ``name`` (minus nested phases) while :func:`collect` is active."""
    if _times is None:
        yield
        return
    t0 = time.process_time()
    _stack.append(0.0)
    try:
        yield
    finally:
        dt = time.process_time() - t0
        nested = _stack.pop()
        if _times is not None:
            _times[name] += dt - nested
        if _stack:
            _stack[-1] += dt


@contextmanager
def collect() -> Iterator[dict[str, float]]:
    """Enable phase accounting for the block; yields the dict it fills (CPU seconds per phase)."""
    global _times
    previous = _times
    _times = defaultdict(float)
    out: dict[str, float] = {}
    try:
        yield out
    finally:
        out.update(_times)
        _times = previous
