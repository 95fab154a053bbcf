"""Networks: the ResNet encoder branches, early fusion and depth decoder (F_est)."""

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
