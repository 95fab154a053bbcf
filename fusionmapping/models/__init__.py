"""Networks: F_est (ResNet or MobileNetV2 branches, early fusion, depth decoder; :mod:`.depth`) and
F_refine (:mod:`.refine`)."""

from .depth import (
    DEPTH_CHECKPOINT_KIND,
    FUSION_STAGES,
    FUSION_VARIANTS,
    DepthNetConfig,
    DepthOutput,
    FusionDepthNet,
    FusionVariant,
    disp_to_depth,
    encode_mask,
    load_depth_checkpoint,
)
from .resnet import ResNet, load_torchvision_state_dict

__all__ = [
    "DEPTH_CHECKPOINT_KIND",
    "FUSION_STAGES",
    "FUSION_VARIANTS",
    "DepthNetConfig",
    "DepthOutput",
    "FusionDepthNet",
    "FusionVariant",
    "ResNet",
    "disp_to_depth",
    "encode_mask",
    "load_depth_checkpoint",
    "load_torchvision_state_dict",
]
