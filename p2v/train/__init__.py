"""One trainer for both routes.

The package: :mod:`~p2v.train.config` (``Stage``, ``TrainConfig``), :mod:`~p2v.train.loop`
(``train``: a run is its stages, a stage its epochs), :mod:`~p2v.train.schedule` (milestone
or plateau learning rate), :mod:`~p2v.train.data` (data sets, per-sample seeding, global
batches), :mod:`~p2v.train.state` (resumable checkpoints, ``--init``, the learning curve
across legs), :mod:`~p2v.train.cache` (the stage-2 cache of decoded views),
:mod:`~p2v.train.distributed` (torchrun, global BatchNorm).

The schedule is the paper's two stages (Implementation Details), written as data:

1. ``single-view``: every network except the fusion, trained on one view per sample
   (Pix2Vox++: encoder, decoder, refiner; the fusion is bypassed, so fused = coarse).
2. ``multi-view``: 1…k random views per batch with the fusion on. As the author prescribes
   for the official code, ``freeze_encoder_decoder`` keeps the stage-1 encoder/decoder fixed
   (their BatchNorm statistics too) and trains the fusion and refiner only.

Adam (β = 0.9, 0.999), lr 1e-3 halved at a milestone in each stage, BCE loss. The
calibrated route uses the same loop with ``stages`` of its own (usually one multi-view stage)
and, optionally, a random yaw per training scene.

Checkpoints (``p2v.checkpoint``): ``last`` after every epoch with the full training state
(resume reaches the same weights as an uninterrupted run: every epoch reseeds all RNGs from
``(seed, epoch)``), ``best`` on the validation IoU. Logs: ``log.csv`` and a progress bar.
Runs under ``torchrun`` (single- or multi-node; only its environment variables are read) with
DistributedDataParallel, gloo on CPU and nccl on GPU. ``batch_size`` is the *global* batch: a
run on W ranks takes the same steps as one process with the same config, up to float rounding:

* data order: one seeded permutation per epoch is cut into global batches and rank r loads
  the r-th slice of each (:class:`GlobalBatchSampler`), so the global batch of every step
  holds the samples a single process would take;
* per-sample randomness (view choice, augmentation, random yaw) is drawn from
  ``(seed, epoch, dataset index)`` (:class:`SampleSeeded`), whichever rank or worker loads
  the sample; the number of views of a multi-view step comes from a generator that every
  rank seeds alike; the global RNGs, seeded per rank, serve nothing that is tied to a sample;
* BatchNorm normalises over the global batch (:func:`sync_batchnorm`), and every rank's loss
  is the mean over an equal shard, so DDP's gradient average is the global batch's gradient;
* rank 0 alone loads checkpoints (resume, ``init_from``, backbone weights) and broadcasts
  weights and optimizer state, so the run folder need not be shared between nodes; rank 0
  alone writes checkpoints, ``log.csv`` and progress; validation is sharded and reduced.
"""

from p2v.models.inference import bf16_supported, to_channels_last  # re-exported
from p2v.train.config import SCHEDULES, Stage, TrainConfig, default_stages
from p2v.train.data import (
    GlobalBatchSampler,
    SampleSeeded,
    _epoch_seed,  # noqa: F401 (tests, benchmarks)
    _sample_seed,  # noqa: F401 (tests, benchmarks)
    _worker_init,  # noqa: F401 (tests, benchmarks)
    draw_views,
    make_dataset,
    make_loader,
    seed_everything,
    to_device,
    views_generator,
    yaw_augment,
)
from p2v.train.distributed import (
    GlobalBatchNorm,
    Ranks,
    all_reduce_sum,
    broadcast_module_state,
    broadcast_object,
    init_distributed,
    sync_batchnorm,
)
from p2v.train.loop import DTYPES, as_model_dtype, autocast, model_dtype, set_stage_mode, train, uses_cache, validate, validate_sharded
from p2v.train.schedule import LRSchedule
from p2v.train.state import LOG_FIELDS, describe_machine, init_from_checkpoint, read_curve, save_training_state

__all__ = [
    "DTYPES",
    "LOG_FIELDS",
    "SCHEDULES",
    "GlobalBatchNorm",
    "GlobalBatchSampler",
    "LRSchedule",
    "Ranks",
    "SampleSeeded",
    "Stage",
    "TrainConfig",
    "all_reduce_sum",
    "as_model_dtype",
    "autocast",
    "bf16_supported",
    "broadcast_module_state",
    "broadcast_object",
    "default_stages",
    "describe_machine",
    "draw_views",
    "init_distributed",
    "init_from_checkpoint",
    "make_dataset",
    "make_loader",
    "model_dtype",
    "read_curve",
    "save_training_state",
    "seed_everything",
    "set_stage_mode",
    "sync_batchnorm",
    "to_channels_last",
    "to_device",
    "train",
    "uses_cache",
    "validate",
    "validate_sharded",
    "views_generator",
    "yaw_augment",
]
