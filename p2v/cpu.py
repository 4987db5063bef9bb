"""Per-CPU choices of the fast paths: which dtype, memory layout and fusion form pay on this CPU.

The CPUs this project meets differ in what pays: on an AVX-512 CPU with AMX-BF16 bf16
autocast runs Pix2Vox++/F training 2.5× faster than fp32, on an AVX2 CPU (no AVX-512, no
AMX) bf16 is emulated and the same step runs 17× *slower* than fp32. So nothing is assumed:
:data:`CHOICES` maps each CPU kind (:func:`cpu_kind`) to the choices measured on it
(``scripts/bench.py``, ``scripts/bench_train.py``; the numbers and how to re-measure them are
in docs/performance.md and ``docs/results/bench_*_{kind}.json``), and the commands apply them
through :func:`choices` and :func:`use_bf16`:

* ``bf16_inference`` / ``bf16_training``: bf16 weights and autocast for inference, bf16
  autocast for training;
* ``channels_last_2d`` / ``channels_last_3d``: channels-last weights (and so activations) for
  the 2-D convolutions (image encoders) and the 3-D ones (decoders, fusion, refiner, 3-D
  U-Net), chosen separately for inference and training;
* ``fusion_channel_block``: the inference form of the multi-scale context-aware fusion pads
  the output channels of its convolutions to a multiple of this (oneDNN's AVX2 kernels work
  on blocks of 8 channels: a 9 -> 16 convolution costs less than a 9 -> 10 one); 1: no padding;
* ``compile_inference``: whether ``torch.compile`` pays for one reconstruction (it does not
  anywhere measured: tens of seconds of compilation per view count);
* ``int8_encoder_inference``: the image encoder in int8 (Pix2Vox++'s, the calibrated route's ResNet stem; :mod:`p2v.models.quantized`,
  oneDNN's kernels, fbgemm's where there are none), and with it the fusions, the decoder and the calibrated
  route's 3-D convolutions where the checkpoint stores their ranges: where neither bf16 nor more fp32 FLOPs are to be had;
* ``int8_over_bf16_resolutions``: where bf16 is the row's choice, Pix2Vox++ at these resolutions still
  runs the int8 forms (float32 around them) when its checkpoint stores their ranges: on AMX the int8
  encoder, decoder and fusion of Pix2Vox++/F 32³ are 1.03-1.4x its bf16 fast path, while at 128³ (the
  decoder in float32) and for the calibrated route bf16 is faster;
* ``keep_freed_memory_training``: glibc's malloc keeps freed memory for reuse during training
  (:func:`keep_freed_memory`) instead of giving every large tensor its own mapping and unmapping it
  when freed, so that a step does not fault in its activations' pages afresh (a 16 x 64 x 112 x 112
  activation is 12,500 pages). An allocator matter rather than an ISA one: measured on AVX2
  (Pix2Vox++/F stage 1, 2 cores: 14.0 -> 15.0 samples/s; stage 2 on the cache 3.8 -> 4.7), on in every row.

Overrides: ``precision`` arguments (``"auto"``, ``"fp32"``, ``"bf16"``, ``"int8"`` (inference:
the int8 encoder, fp32 elsewhere), the commands' ``--precision``) and, process-wide, :func:`set_precision` or the environment variable
``P2V_PRECISION``; ``P2V_CPU_KIND`` names the kind to use instead of the detected one (to
reproduce another kind's choices). oneDNN's ``ONEDNN_MAX_CPU_ISA`` caps the kind (an AMX CPU
limited to AVX2 instructions gets the AVX2 row). Forcing bf16 where the table says it does
not pay prints a one-line warning with the measured slowdown: never silently slow.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import torch

PRECISIONS = ("auto", "fp32", "bf16", "int8")
KINDS = ("amx", "avx512_bf16", "avx512", "avx2", "default")


@dataclass(frozen=True)
class CpuChoices:
    """What pays on one CPU kind (see the module docstring); ``measured`` says where the row comes from."""

    kind: str
    bf16_inference: bool
    bf16_training: bool
    channels_last_2d_inference: bool
    channels_last_3d_inference: bool
    channels_last_2d_training: bool
    channels_last_3d_training: bool
    fusion_channel_block: int
    compile_inference: bool
    measured: str
    bf16_slowdown: float | None = None  # bf16 time / fp32 time where bf16 does not pay (measured)
    int8_encoder_inference: bool = False
    keep_freed_memory_training: bool = True
    int8_over_bf16_resolutions: tuple[int, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# The decision table. Numbers: docs/performance.md, docs/results/bench_*.json.
CHOICES: dict[str, CpuChoices] = {
    # AVX-512 + AMX-BF16 (the reference machine, 2 cores): bf16 autocast 2.5x fp32 in training
    # (15 -> 41 samples/s, Pix2Vox++/F stage 1), inference fast path 7.6 ms at 1 view with bf16;
    # channels-last 2-3x faster for the 3-D convolutions (backward included).
    # Pix2Vox++ 32^3 with its int8 forms (AMX-INT8 through oneDNN) against its bf16 fast path, interleaved
    # (Intel Xeon, 2 cores): F32 6.2 / 14.2 / 23.7 / 39.2 ms against 8.5 / 15.7 / 27.8 / 48.1 at 1 / 2 / 4 / 8
    # views, A32 44.3 / 140.0 against 49.9 / 153.3 at 1 / 8; slower at 128^3 (F128 140.6 against 77.4 at 1
    # view) and for the calibrated route (LSM32 121.9 against 86.0 at 8 views): there bf16.
    "amx": CpuChoices(
        "amx", True, True, True, True, True, True, 1, False, "measured (AVX-512 + AMX-BF16, 2 cores)", int8_over_bf16_resolutions=(32,)
    ),
    # AVX-512-BF16 without AMX: native bf16 dot products (no emulation); not measured here,
    # so the AMX row's choices.
    "avx512_bf16": CpuChoices("avx512_bf16", True, True, True, True, True, True, 1, False, "not measured: the AMX row's choices"),
    # AVX-512 without BF16: bf16 is emulated as on AVX2, so fp32; layouts as the AMX row.
    "avx512": CpuChoices("avx512", False, False, True, True, True, True, 1, False, "not measured: fp32 (bf16 is emulated), layouts of the AMX row"),
    # AVX2 only (AMD EPYC, 2 cores, 2026-12-17): bf16 autocast 17x slower than fp32 in training
    # (0.7 vs 11.9 samples/s); inference, fp32, 1 thread: channels-last for both families
    # (F32 at 8 views 564 ms; 629 with NCHW 2-D convolutions, 662 with NCDHW 3-D ones);
    # training stage 1 batch 8: 1411 ms channels-last, 1382 with NCHW 2-D convolutions (within
    # the noise), stage 2 on the cache: 2913 vs 2918 ms: channels-last kept; the padded fusion
    # 11-15 % faster than the unpadded one.
    # int8 encoder (fbgemm): 1.6x the fp32 encoder (2 cores: 15.9 -> 10.0 ms at 1 view, 122 -> 75
    # ms at 8), IoU@0.3 unchanged within 0.0005 (39 objects, 1 and 4 views); oneDNN's int8 kernels
    # 1.02-1.11x fbgemm's for the whole Pix2Vox++/F at 1-8 views, IoU within 0.0004 of fp32.
    "avx2": CpuChoices(
        "avx2", False, False, True, True, True, True, 8, False, "measured (AMD EPYC, AVX2, 2 cores)", bf16_slowdown=17.0, int8_encoder_inference=True
    ),
    # Anything else (no AVX2, other architectures): fp32, the layouts the code always used.
    "default": CpuChoices("default", False, False, True, True, True, True, 1, False, "not measured: fp32, channels-last"),
}

_ISA_CAPS = {"avx2": "avx2", "avx512_core": "avx512", "avx512_core_vnni": "avx512", "avx512_core_bf16": "avx512_bf16"}
_forced_precision: str | None = None


def _capabilities() -> dict[str, Any]:
    get = getattr(torch.cpu, "get_capabilities", None)
    try:
        return dict(get()) if get is not None else {}
    except Exception:  # noqa: BLE001 (an unknown CPU reports nothing rather than failing a command)
        return {}


@lru_cache(maxsize=1)
def detected_kind() -> str:
    """The kind of this machine's CPU from its instruction sets (before ``P2V_CPU_KIND``)."""
    caps = _capabilities()
    if caps:
        if caps.get("amx_bf16") and caps.get("avx512_bf16"):
            kind = "amx"
        elif caps.get("avx512_bf16"):
            kind = "avx512_bf16"
        elif caps.get("avx512_f"):
            kind = "avx512"
        elif caps.get("avx2") and caps.get("fma3"):
            kind = "avx2"
        else:
            kind = "default"
    else:  # an older torch: ATen's dispatch level
        cap = torch.backends.cpu.get_cpu_capability()
        kind = "amx" if "AMX" in cap else "avx512" if "AVX512" in cap else "avx2" if "AVX2" in cap else "default"
    isa = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").lower()
    capped = _ISA_CAPS.get(isa)
    if capped is not None and KINDS.index(capped) > KINDS.index(kind):
        kind = capped
    return kind


def cpu_kind() -> str:
    """The CPU kind whose row of :data:`CHOICES` applies: ``P2V_CPU_KIND`` if set, else :func:`detected_kind`."""
    forced = os.environ.get("P2V_CPU_KIND", "").strip().lower()
    if forced:
        if forced not in CHOICES:
            from p2v.errors import P2VError

            raise P2VError(f"P2V_CPU_KIND={forced!r} is not a CPU kind (choose from {', '.join(KINDS)})")
        return forced
    return detected_kind()


def choices(device: str | torch.device | None = None) -> CpuChoices:
    """The row of :data:`CHOICES` for this CPU (for a CUDA device: bf16 where the GPU has it, channels-last)."""
    if device is not None and torch.device(device).type == "cuda":
        bf16 = torch.cuda.is_bf16_supported()
        return CpuChoices("cuda", bf16, bf16, True, True, True, True, 1, False, "GPU: bf16 where supported")
    return CHOICES[cpu_kind()]


def set_precision(precision: str | None) -> None:
    """Process-wide precision override (``"auto"``/None: the table, ``"fp32"``, ``"bf16"``); what ``--precision`` sets."""
    global _forced_precision
    _forced_precision = None if precision in (None, "auto") else _check_precision(precision)


def _check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        from p2v.errors import P2VError

        raise P2VError(f"unknown precision {precision!r} (choose from {', '.join(PRECISIONS)})")
    return precision


def requested_precision(precision: str | bool | None = "auto") -> str:
    """``"auto"``, ``"fp32"`` or ``"bf16"``: the argument (True = auto, False = fp32), else :func:`set_precision`, else ``P2V_PRECISION``."""
    if precision is False:
        return "fp32"
    if precision not in (None, True, "auto"):
        return _check_precision(str(precision))
    if _forced_precision is not None:
        return _forced_precision
    env = os.environ.get("P2V_PRECISION", "").strip().lower()
    return _check_precision(env) if env else "auto"


def use_bf16(device: str | torch.device, precision: str | bool | None = "auto", training: bool = False) -> bool:
    """Whether to run bf16 (autocast, and bf16 weights for inference) on ``device``.

    ``precision``: ``"auto"`` (or True/None) takes the table's choice for the device, unless
    :func:`set_precision` or ``P2V_PRECISION`` forces one; ``"fp32"`` (or False) and ``"bf16"``
    force it. bf16 forced where the table measured it to be slower prints a warning once.
    """
    row = choices(device)
    want = requested_precision(precision)
    pays = row.bf16_training if training else row.bf16_inference
    if want == "auto":
        return pays
    if want in ("fp32", "int8"):
        return False
    if not pays:
        _warn_slow_bf16(row)
    return True


def use_int8(device: str | torch.device, precision: str | bool | None = "auto") -> bool:
    """Whether inference runs Pix2Vox++'s image encoder in int8 on ``device`` (CPU only).

    ``"auto"``: the table's ``int8_encoder_inference``; ``"int8"``: forced; ``"fp32"``/``"bf16"``:
    no. False wherever this PyTorch has no quantized CPU kernels.
    """
    if device is not None and torch.device(device).type != "cpu":
        return False
    want = requested_precision(precision)
    if want == "auto":
        want = "int8" if choices(device).int8_encoder_inference else "fp32"
    return want == "int8" and int8_available()


def int8_over_bf16(device: str | torch.device, resolution: int, precision: str | bool | None = "auto") -> bool:
    """Whether Pix2Vox++ at ``resolution`` runs its int8 forms instead of bf16 on ``device``: the table's
    ``int8_over_bf16_resolutions`` where bf16 is its choice and ``precision`` is ``"auto"``."""
    if device is None or torch.device(device).type != "cpu" or requested_precision(precision) != "auto":
        return False
    row = choices(device)
    return row.bf16_inference and resolution in row.int8_over_bf16_resolutions and int8_available()


@lru_cache(maxsize=1)
def int8_available() -> bool:
    """Whether quantized convolutions run here (fbgemm's ``x86`` engine, and PyTorch's eager quantization)."""
    if "x86" not in torch.backends.quantized.supported_engines:
        return False
    try:
        import p2v.models.quantized  # noqa: F401  (torch.ao.quantization, deprecated upstream)
    except ImportError:
        return False
    return True


_warned: set[str] = set()


def _warn_slow_bf16(row: CpuChoices) -> None:
    if row.kind in _warned:
        return
    _warned.add(row.kind)
    slow = f" (measured {row.bf16_slowdown:g}x slower than fp32)" if row.bf16_slowdown else ""
    print(f"warning: bf16 forced on a CPU of kind {row.kind}, where bf16 does not pay{slow}; see docs/performance.md", file=sys.stderr)


# glibc's <malloc.h>: mallopt parameters; what its dynamic thresholds converge to in a process
# that frees large blocks (the mapping threshold rises to at most 32 MiB, the trim one to twice it)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -3, -4
_DEFAULT_TRIM_THRESHOLD, _DEFAULT_MMAP_THRESHOLD, _DEFAULT_MMAP_MAX = 64 * 2**20, 32 * 2**20, 65536


@lru_cache(maxsize=1)
def _glibc():
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return None
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        return libc if hasattr(libc, "mallopt") else None
    except OSError:
        return None


def keep_freed_memory(keep: bool = True) -> bool:
    """Make glibc's malloc keep freed memory for reuse (``keep``) or return it to its defaults.

    By default glibc gives every allocation above a threshold (at most 32 MiB) its own memory
    mapping and unmaps it when it is freed, so every training step maps its large activations
    afresh and the kernel zero-fills each of their pages on first touch; kept (``M_MMAP_MAX`` 0,
    ``M_TRIM_THRESHOLD`` at its maximum) freed blocks are reused by the next step. Process-wide;
    the resident memory then stays at its peak until the defaults are restored (``keep`` False:
    the thresholds glibc's dynamic ones converge to, 32 MiB to map and 64 MiB to trim, and the
    kept memory returned with ``malloc_trim``). Returns
    whether it applied (glibc only; elsewhere nothing changes).
    """
    libc = _glibc()
    if libc is None:
        return False
    if keep:
        return bool(libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)) and bool(libc.mallopt(_M_MMAP_MAX, 0))
    # Setting a threshold ends glibc's dynamic ones: set them to where those converge.
    done = all(libc.mallopt(k, v) for k, v in ((_M_MMAP_MAX, _DEFAULT_MMAP_MAX), (_M_MMAP_THRESHOLD, _DEFAULT_MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD)))
    libc.malloc_trim(0)  # what was kept goes back to the system (its pages are faulted in again when reused)
    return done


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else what platform reports)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    name = _capabilities().get("cpu_name")
    return str(name or platform.processor() or platform.machine())


def describe(device: str | torch.device | None = None) -> dict[str, Any]:
    """What every benchmark JSON records about the machine: CPU model, ISA, kind and its choices, cores, threads."""
    caps = _capabilities()
    isa = [k for k in ("avx2", "fma3", "avx512_f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16") if caps.get(k)]
    out: dict[str, Any] = {
        "cpu_model": cpu_model(),
        "cpu_kind": cpu_kind(),
        "cpu_kind_detected": detected_kind(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "isa": isa,
        "cpu_count": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "choices": choices(device).to_dict(),
    }
    if device is not None and torch.device(device).type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return out


__all__ = [
    "CHOICES",
    "KINDS",
    "PRECISIONS",
    "CpuChoices",
    "choices",
    "cpu_kind",
    "cpu_model",
    "describe",
    "detected_kind",
    "requested_precision",
    "int8_available",
    "keep_freed_memory",
    "set_precision",
    "use_bf16",
    "use_int8",
]
