"""Adam for the pose refinements, without ``torch.optim``.

Constructing any ``torch.optim`` optimizer imports ``torch._dynamo`` (its ``__init__`` is
wrapped to disable compilation), which costs seconds of a command's start on a 2-core
machine, for a refinement of a few dozen parameters. This is the same algorithm
(Kingma and Ba 2015, as ``torch.optim.Adam`` with its defaults: no weight decay, no AMSGrad,
bias-corrected moments, ``eps`` added to the root of the second moment); ``tests/test_calib_optim.py``
checks that both take the same steps.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor


class Adam:
    """``Adam(params, lr)`` with ``zero_grad()`` and ``step()``, as ``torch.optim.Adam``."""

    def __init__(self, params: Iterable[Tensor], lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.lr, self.betas, self.eps = float(lr), betas, float(eps)
        self.t = 0
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1**self.t, 1 - b2**self.t
        for p, m, v in zip(self.params, self.m, self.v):
            if p.grad is None:
                continue
            g = p.grad
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (v.sqrt() / c2**0.5).add_(self.eps)
            p.addcdiv_(m, denom, value=-self.lr / c1)
