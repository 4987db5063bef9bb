"""The training configuration: the stages of the schedule and everything else a run needs (saved with its checkpoints)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from p2v.errors import P2VError


@dataclass
class Stage:
    name: str
    epochs: int
    max_views: int = 1  # views per sample: 1, or a random 1…max_views per batch
    fusion: bool = True
    freeze_encoder_decoder: bool = False
    lr: float = 1e-3
    milestone: int | None = None  # epoch within the stage at which lr is halved ("milestone" schedule)
    schedule: str = "milestone"  # "milestone", or "plateau": halve lr when val IoU stalls, end the stage at min_lr
    patience: int = 4  # plateau: epochs without a better val IoU before lr is halved
    min_lr: float = 6e-5  # plateau: the stage ends when lr would drop below this (after its patience there)


@dataclass
class TrainConfig:
    data: str
    out: str
    route: str = "uncalibrated"
    model: dict[str, Any] = field(default_factory=dict)
    split_file: str | None = None
    categories: list[str] | None = None
    resolution: int = 32
    stages: list[Stage] = field(default_factory=list)
    batch_size: int = 32
    workers: int = 2
    seed: int = 0
    bf16: bool = True  # bf16 autocast where the device has bf16 (AVX-512/AMX CPU, GPU): 2.4x fp32 here, same IoU (scripts/bench_train.py)
    dtype: str = "float32"  # "float64": weights and data in double (exact comparisons of runs, ~2.5x slower on CPU)
    channels_last: bool = True
    batch_split: int = 1  # > 1: each step's batch in this many slices, forward and backward side by side on threads (p2v.train.split; BatchNorm per slice)
    keep_freed_memory: bool | None = None  # CPU: malloc keeps freed memory for the next step (p2v.cpu.keep_freed_memory); None: the CPU kind's choice
    random_yaw: bool = False  # calibrated route: rotate each scene about +Y (cameras + voxels)
    view_weights: list[float] | None = None  # multi-view stages: relative weights of drawing 1, 2, … max_views views per step (None: uniform)
    val_views: int = 0  # views for validation (0: the stage's max_views)
    val_every: int = 1
    max_objects_per_category: int | None = None
    cache_images: bool = True
    augment: bool = True  # the official training augmentation (off: test-time preprocessing, random views still)
    checkpoint_every: int = 1  # epochs between "last" checkpoints (always at the end of a stage)
    steps_per_epoch: int | None = None  # cap (tests, quick runs)
    resume: bool = True
    init_from: str | None = None  # start from another run's weights (e.g. stage 1 shared by several fusions)
    stage2_cache: bool = True  # frozen stages: decode the views once (p2v.stage2_cache), train on the cached grids
    cache_draws: int = 0  # augmented views cached per object (0: the stage's max_views + 1)
    cache_dtype: str = "float16"
    on_bad_sample: str = "error"  # "skip": drop samples whose files cannot be read, listed in OUT/bad_samples.json
    max_bad_fraction: float = 0.01  # skip: stop once more than this fraction of a split is bad
    prior_model: str | None = None  # calibrated route with prior_input: the uncalibrated checkpoint of the prior ("bundled": Pix2Vox++/F)
    prior_dropout: float = 0.3  # calibrated route with prior_input: fraction of training samples without the prior
    ema_decay: float = 0.0  # > 0: validate and save as "best" an exponential moving average of the weights (Polyak averaging), updated every step

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["stages"] = [Stage(**s) for s in d.get("stages", [])]
        known = {f.name for f in dataclasses.fields(TrainConfig)}
        return TrainConfig(**{k: v for k, v in d.items() if k in known})


def default_stages(
    route: str,
    stage1_epochs: int,
    stage2_epochs: int,
    max_views: int,
    freeze: bool,
    lr: float = 1e-3,
    schedule: str = "milestone",
    patience: int = 4,
    freeze_per_view: bool = False,
) -> list[Stage]:
    """The paper's schedule (250 + 100 epochs, lr halved at 150) scaled to the given lengths.

    ``freeze_per_view`` (calibrated route): train the 3D part only, the per-view part
    (image encoder, view block, fusion: ``LSMFusionNet.frozen_parts``) frozen.

    ``schedule="plateau"`` replaces the fixed milestone by halving at a plateau of the
    validation IoU (``patience`` epochs without a better one); the epochs are then a cap.
    """
    if schedule not in SCHEDULES:
        raise P2VError(f"unknown learning-rate schedule {schedule!r} (choose from {', '.join(SCHEDULES)})")

    def stage(name: str, epochs: int, views: int, fusion: bool, frozen: bool) -> Stage:
        return Stage(name, epochs, views, fusion, frozen, lr, milestone=int(0.6 * epochs) or None, schedule=schedule, patience=patience)

    if route == "calibrated":
        return [stage("multi-view", stage1_epochs + stage2_epochs, max_views, True, freeze_per_view)]
    stages = []
    if stage1_epochs:
        stages.append(stage("single-view", stage1_epochs, 1, False, False))
    if stage2_epochs:
        stages.append(stage("multi-view", stage2_epochs, max_views, True, freeze))
    return stages


SCHEDULES = ("milestone", "plateau")
