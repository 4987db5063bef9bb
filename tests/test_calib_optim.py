"""calib.optim.Adam takes the steps torch.optim.Adam takes."""

from __future__ import annotations

import torch

from calib.optim import Adam


def test_adam_matches_torch_optim():
    torch.manual_seed(0)
    target = torch.randn(5, 3)
    a = torch.randn(5, 3, requires_grad=True)
    b = a.detach().clone().requires_grad_()
    extra = torch.zeros(2, requires_grad=True)  # never gets a gradient: left alone by both
    ours, theirs = Adam([a, extra], lr=0.05), torch.optim.Adam([b], lr=0.05)
    for _ in range(40):
        for p, opt in ((a, ours), (b, theirs)):
            opt.zero_grad()
            loss = ((p - target) ** 4).sum() + p.sin().sum()
            loss.backward()
            opt.step()
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)
    assert a.grad is not None and extra.grad is None and torch.equal(extra, torch.zeros(2))
    ours.zero_grad()
    assert a.grad is None
