"""Pix2Vox++ networks: encoder, decoder, fusion (mctx / ctx / avg), refiner, :func:`build_model`.

>>> from p2v.models import build_model
>>> model = build_model("F", resolution=32)          # Pix2Vox++/F, 32³, no refiner
>>> out = model(images)                              # images (B, V, 3, 224, 224)
>>> out.volume.shape                                 # (B, 32, 32, 32)

The fusion modules share one interface, ``fusion(context, values, views)``, so the
calibrated route (``lsm_fusion``) reuses them on its feature grids.
"""

from p2v.models.decoder import DECODER_CHANNELS, Decoder
from p2v.models.encoder import Encoder, load_backbone_weights
from p2v.models.fusion import AverageFusion, ContextFusion, MultiScaleContextFusion, make_fusion
from p2v.models.pix2vox import ModelConfig, Pix2VoxOutput, Pix2VoxPP, build_model, count_parameters
from p2v.models.refiner import REFINER_CHANNELS, Refiner

__all__ = [
    "DECODER_CHANNELS",
    "REFINER_CHANNELS",
    "AverageFusion",
    "ContextFusion",
    "Decoder",
    "Encoder",
    "ModelConfig",
    "MultiScaleContextFusion",
    "Pix2VoxOutput",
    "Pix2VoxPP",
    "Refiner",
    "build_model",
    "count_parameters",
    "load_backbone_weights",
    "make_fusion",
]
