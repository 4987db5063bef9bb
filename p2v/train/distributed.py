"""Distributed primitives of the trainer (torchrun, DDP): where a process stands, collectives, global BatchNorm on any device."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from p2v.errors import P2VError


def unwrap(model: nn.Module) -> nn.Module:
    """The model inside a DistributedDataParallel wrapper (or the model itself)."""
    return model.module if hasattr(model, "module") else model


@dataclass(frozen=True)
class Ranks:
    """Where this process stands in the run: ``rank`` of ``world`` processes (1 without
    torchrun), and the device its collectives' tensors live on (nccl: the GPU; gloo: the CPU)."""

    rank: int = 0
    world: int = 1
    comm_device: torch.device = torch.device("cpu")  # noqa: RUF009 (torch.device is immutable)

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str | torch.device | None) -> tuple[Ranks, torch.device, bool]:
    """Join the process group that ``torchrun`` describes in the environment, if any.

    Reads only torchrun's variables (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``,
    ``MASTER_ADDR``/``MASTER_PORT`` through the ``env://`` rendezvous), so the same command
    runs on one node or many. The device defaults to ``cuda:LOCAL_RANK`` where CUDA is
    available, else the CPU; the backend follows the device (nccl on CUDA, gloo otherwise).
    Returns the ranks, the device, and whether this call created the process group (and
    should destroy it at the end).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device is None:
        device = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", local_rank)
    if world <= 1:
        return Ranks(), device, False
    import torch.distributed as dist

    if not dist.is_available():
        raise P2VError(f"WORLD_SIZE={world} asks for distributed training, but this PyTorch build has no torch.distributed")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    created = not dist.is_initialized()
    if created:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    comm_device = device if dist.get_backend() == "nccl" else torch.device("cpu")
    return Ranks(dist.get_rank(), dist.get_world_size(), comm_device), device, created


def broadcast_object(obj: Any, ranks: Ranks) -> Any:
    """Rank 0's ``obj`` on every rank (pickled; tensors in it should be on the CPU)."""
    if not ranks.distributed:
        return obj
    import torch.distributed as dist

    box = [obj if ranks.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def broadcast_module_state(model: nn.Module, ranks: Ranks) -> None:
    """Copy rank 0's parameters and buffers into every rank's model, in place.

    Called before the weights go channels-last (collectives want contiguous tensors).
    """
    if not ranks.distributed:
        return
    import torch.distributed as dist

    with torch.no_grad():
        for t in model.state_dict().values():
            dist.broadcast(t, src=0)


def all_reduce_sum(values: list[float], ranks: Ranks) -> list[float]:
    """Element-wise sum over the ranks of a few numbers (float64)."""
    if not ranks.distributed:
        return list(values)
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=ranks.comm_device)
    dist.all_reduce(t)
    return t.cpu().tolist()


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks whose backward sums the gradients over the ranks.

    Each rank's loss is a function of the sum; the gradient of the sum of all ranks' losses
    with respect to this rank's input is the sum of the ranks' output gradients. DDP then
    averages the parameter gradients, which makes the gradient of the global mean loss.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        import torch.distributed as dist

        x = x.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(x)
        return x

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return _AllReduceSum.apply(grad)


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are those of the global batch, on any device.

    ``torch.nn.SyncBatchNorm`` runs on GPUs only (PyTorch rejects CPU input); this is the
    same computation for the CPU (gloo): per-channel sums and squared deviations are summed
    over the ranks by a differentiable all-reduce (two per layer), then the layer normalises
    and updates its running statistics (unbiased variance, ``momentum``) as
    ``nn.BatchNorm{1,2,3}d`` does over the whole batch. Statistics are computed in float32 (float64 for float64 input).
    In eval mode, or without a process group of several ranks, it is a plain BatchNorm.
    Parameter and buffer names match ``nn.BatchNorm*d``, so checkpoints load either way.
    """

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"expected at least 2-D input (N, C, ...), got {x.dim()}-D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        self._check_input_dim(x)
        if not self.training or not (dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)  # evaluation, or a single process: nothing to share
        factor = 0.0
        if self.track_running_stats and self.num_batches_tracked is not None:
            self.num_batches_tracked.add_(1)
            factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
        dims = [0, *range(2, x.dim())]
        shape = [1, -1] + [1] * (x.dim() - 2)
        xf = x if x.dtype == torch.float64 else x.float()
        local = torch.cat([xf.sum(dims), xf.new_tensor([x.numel() / x.shape[1]])])
        total = _AllReduceSum.apply(local)
        count = total[-1]
        mean = total[:-1] / count
        dev = xf - mean.view(shape)
        var = _AllReduceSum.apply((dev * dev).sum(dims)) / count
        y = dev * torch.rsqrt(var + self.eps).view(shape)
        if self.weight is not None:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                n = float(count)
                self.running_mean.lerp_(mean.detach().to(self.running_mean.dtype), factor)
                self.running_var.lerp_((var.detach() * (n / max(n - 1.0, 1.0))).to(self.running_var.dtype), factor)
        return y.to(x.dtype)


def sync_batchnorm(model: nn.Module, device: torch.device) -> nn.Module:
    """Every BatchNorm of ``model`` normalising over the global batch of all ranks.

    ``torch.nn.SyncBatchNorm`` on CUDA, :class:`GlobalBatchNorm` elsewhere (the CPU, where
    SyncBatchNorm refuses to run). Returns the converted model (the root may be replaced).
    """
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    return _to_global_batchnorm(model)


def _to_global_batchnorm(module: nn.Module) -> nn.Module:
    out = module
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, GlobalBatchNorm):
        out = GlobalBatchNorm(module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats)
        if module.affine:
            out.weight, out.bias = module.weight, module.bias
        out.running_mean, out.running_var, out.num_batches_tracked = module.running_mean, module.running_var, module.num_batches_tracked
        out.train(module.training)
    for name, child in module.named_children():
        out.add_module(name, _to_global_batchnorm(child))
    return out


_CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_CHANNELS_LAST = {4: torch.channels_last, 5: torch.channels_last_3d}


def _runs_channels_last(model: nn.Module, dim: int) -> bool:
    """Whether ``model``'s ``dim``-D convolution weights are channels-last (and so its activations)."""
    fmt = _CHANNELS_LAST.get(dim)
    if fmt is None:
        return False
    for m in model.modules():
        w = getattr(m, "weight", None)
        if isinstance(m, _CONVS) and w is not None and w.dim() == dim and not w.is_contiguous() and w.is_contiguous(memory_format=fmt):
            return True
    return False


def match_gradient_layout(model: nn.Module, device_type: str = "cpu", autocast_dtype: torch.dtype | None = None) -> int:
    """Give each trainable convolution parameter the strides its gradient will have; in place.

    A weight with a size-1 dimension (a 1×1 convolution, one input channel) is at once
    contiguous and channels-last, and which strides it carries is an accident of how it was
    made, while the convolution's backward picks its own (oneDNN's float32 backward of a 1×1
    convolution gives channels-last strides, its bf16 backward contiguous ones). Autograd
    accepts either, but DDP's buckets copy the view layout of the parameter, and a gradient
    with other strides is copied into its bucket view on every step (and warned about: "Grad
    strides do not match bucket view strides"). Each such convolution runs once on a tiny
    input laid out like the model's activations (under ``autocast_dtype`` autocast when
    given, as the training step), and the parameter is re-strided to the gradient's strides;
    its values do not change. Call it before wrapping the model in DDP. Returns how many
    parameters were re-strided.
    """
    import copy

    changed = 0
    for m in list(model.modules()):
        if not isinstance(m, _CONVS) or m.weight is None or not m.weight.requires_grad or 1 not in m.weight.shape:
            continue
        w = m.weight
        transposed = isinstance(m, (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d))
        if transposed:
            sizes = [2] * (w.dim() - 2)
        else:
            sizes = [d * (k - 1) + 1 + s for k, d, s in zip(m.kernel_size, m.dilation, m.stride)]
        x = torch.randn(2, m.in_channels, *sizes, dtype=w.dtype, device=w.device)
        if _runs_channels_last(model, w.dim()):
            x = x.contiguous(memory_format=_CHANNELS_LAST[w.dim()])
        probe = copy.deepcopy(m).train()
        with torch.enable_grad():
            with torch.autocast(device_type, dtype=autocast_dtype or torch.bfloat16, enabled=autocast_dtype is not None):
                y = probe(x)
            y.float().sum().backward()
        for name in ("weight", "bias"):
            p, g = getattr(m, name), getattr(probe, name).grad if getattr(probe, name) is not None else None
            if p is None or g is None or not p.requires_grad or g.stride() == p.stride():
                continue
            p.data = torch.empty_strided(p.shape, g.stride(), dtype=p.dtype, device=p.device).copy_(p.data)
            changed += 1
    return changed


def wrap_ddp(model: nn.Module, device: torch.device, find_unused_parameters: bool, autocast_dtype: torch.dtype | None = None) -> nn.Module:
    """``model`` in DistributedDataParallel, its gradients as the buckets' views.

    :func:`match_gradient_layout` first, so that every gradient lands in its bucket view as it
    is (no per-step layout copies, no stride warnings). ``autocast_dtype``: the autocast
    dtype of the training step (None: none).
    """
    from torch.nn.parallel import DistributedDataParallel as DDP

    match_gradient_layout(model, device.type, autocast_dtype)
    return DDP(
        model,
        device_ids=[device.index] if device.type == "cuda" else None,
        find_unused_parameters=find_unused_parameters,
        gradient_as_bucket_view=True,
    )
