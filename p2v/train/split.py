"""A training step's batch in slices, each slice's forward and backward on a thread of its own.

On a CPU with few cores a step's big operations run faster one core each, side by side, than
on all cores each, one after the other: the weight gradients of the 3×3 convolutions, BatchNorm
and the pointwise layers gain less from a second thread than from a second slice (Pix2Vox++/F
on 2 AVX2 cores, freed memory kept: stage 1 15.0 samples/s as one batch on two threads, 15.6 as
two slices on one thread each; stage 2 on the cache 4.7 and 5.9; docs/performance.md). Autograd accumulates the
slices' gradients into the same parameters (PyTorch supports concurrent backward passes that
share leaves; the sum of two is the same in either order), each slice's loss weighted by its
share of the batch, so the gradient is the whole batch's, except that **BatchNorm normalises
over each slice**, as ``nn.DataParallel`` does on several GPUs: that is why it is an option
(``TrainConfig.batch_split``), not a default. The running statistics are updated by both slices
without a lock (an update may be lost; they are averages).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from torch import Tensor, nn

from p2v.train.precision import autocast


def batch_slices(batch: dict[str, Any], parts: int) -> list[tuple[dict[str, Any], int]]:
    """``batch`` cut into ``parts`` nearly equal slices along the batch dimension (empty ones
    left out), each with its number of samples; what is not a tensor of the batch's length is shared."""
    n = batch["voxels"].shape[0] if "voxels" in batch else next(v.shape[0] for v in batch.values() if torch.is_tensor(v))
    out = []
    for idx in torch.arange(n).tensor_split(parts):
        if len(idx) == 0:
            continue
        a, b = int(idx[0]), int(idx[-1]) + 1
        out.append(({k: v[a:b] if torch.is_tensor(v) and v.dim() > 0 and v.shape[0] == n else v for k, v in batch.items()}, b - a))
    return out


class BatchSplitter:
    """``parts`` threads of ``threads_per_part`` torch threads each; :meth:`forward_backward` is one step's loss and gradients."""

    def __init__(self, parts: int, threads_per_part: int | None = None):
        if parts < 2:
            raise ValueError("a batch split needs at least 2 parts")
        self.parts = parts
        self.threads_per_part = threads_per_part or max(1, torch.get_num_threads() // parts)
        self._pool = ThreadPoolExecutor(parts, thread_name_prefix="batch-slice", initializer=torch.set_num_threads, initargs=(self.threads_per_part,))

    def forward_backward(self, route, net: nn.Module, batch: dict[str, Any], views: int, device: torch.device, use_bf16: bool) -> Tensor:
        """Forward and backward of every slice on its thread; returns the batch's loss (detached).

        The gradients accumulate into ``net``'s parameters as one backward of the whole batch's
        mean loss would put them (up to BatchNorm over slices); zero them before, step after.
        """
        slices = batch_slices(batch, self.parts)
        n = sum(count for _, count in slices)

        def work(part: dict[str, Any], count: int) -> Tensor:
            w = count / n
            with autocast(device, use_bf16):  # autocast and grad mode are per thread
                res = route.forward(net, part, views, with_loss=True)
            (res.loss * w).backward()
            return res.loss.detach() * w

        futures = [self._pool.submit(work, part, count) for part, count in slices]
        return torch.stack([f.result() for f in futures]).sum()

    def close(self) -> None:
        self._pool.shutdown(wait=True)
