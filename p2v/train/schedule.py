"""The learning rate of a stage: a fixed milestone (the paper's shape) or halving at plateaus of the validation IoU."""

from __future__ import annotations

import math
from typing import Any

import torch

from p2v.train.config import Stage


class LRSchedule:
    """The learning rate of one stage: halved at a fixed epoch, or at plateaus of the val IoU.

    ``plateau``: after ``patience`` epochs without a better validation IoU the rate is halved;
    when it would fall below ``min_lr`` the stage is over (:attr:`done`). Its state (best,
    epochs since, done) is saved with the optimizer's, so a resumed run continues alike.
    """

    def __init__(self, opt: torch.optim.Optimizer, stage: Stage):
        self.opt, self.stage = opt, stage
        self.best, self.since, self.done = -math.inf, 0, False
        milestones = [stage.milestone] if stage.schedule == "milestone" and stage.milestone else []
        self.milestones = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=0.5)

    def step(self, val_iou: float) -> None:
        """Called once at the end of every epoch with its validation IoU (nan when none)."""
        self.milestones.step()
        if self.stage.schedule != "plateau" or math.isnan(val_iou):
            return
        if val_iou > self.best:
            self.best, self.since = val_iou, 0
            return
        self.since += 1
        if self.since < self.stage.patience:
            return
        self.since = 0
        lr = self.opt.param_groups[0]["lr"] * 0.5
        if lr < self.stage.min_lr * (1 - 1e-9):
            self.done = True
            return
        for group in self.opt.param_groups:
            group["lr"] = group["lr"] * 0.5

    def state_dict(self) -> dict[str, Any]:
        return {**self.milestones.state_dict(), "plateau": {"best": self.best, "since": self.since, "done": self.done}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = dict(state)
        plateau = state.pop("plateau", None)
        self.milestones.load_state_dict(state)
        if plateau:
            self.best, self.since, self.done = float(plateau["best"]), int(plateau["since"]), bool(plateau["done"])
