"""Mixed precision of a training step: the bf16 autocast context the loop and the stage-2 cache share.

Its own module so that :mod:`p2v.train.loop` (which builds the cache) and
:mod:`p2v.train.cache` (which runs the frozen networks under it) need not import each other.
"""

from __future__ import annotations

import contextlib

import torch


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast on ``device`` when ``enabled``, else a context that does nothing."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)
