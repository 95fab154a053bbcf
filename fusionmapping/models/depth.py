"""F_est: the depth estimation network of paper Sec. III-B (Monodepth2 + 3D-Mask early fusion).

The image goes through a trunk (``DepthNetConfig.encoder``: ResNet-18/34 or MobileNetV2); the
3D-Mask goes through a second trunk of the same kind with one input channel; after each of the
first ``k`` stages the mask branch's output is summed into the image branch ("early fusion k",
paper Sec. IV-A.1). A U-Net style decoder with skip connections turns the fused features into a
sigmoid disparity at ``num_scales`` scales (4 by default), converted to depth over [0.1, 100] m.

Stage boundaries (1-based; the ResNet split of :mod:`.resnet` shown, MobileNetV2's in
:mod:`.mobilenet`)::

    stage  layers             output size   channels (width_mult = 1)
    1      conv1+bn1+relu     H/2  x W/2     64
    2      maxpool+layer1     H/4  x W/4     64
    3      layer2             H/8  x W/8    128
    4      layer3             H/16 x W/16   256
    5      layer4             H/32 x W/32   512

    none   no mask branch (the Monodepth2 baseline)
    ef1    image_1 + mask_1                            (mask branch: stage 1 only)
    ef2    image_1 + mask_1, image_2 + mask_2          (mask branch: stages 1-2)
    ef3    image_1 + mask_1, ..., image_3 + mask_3     (mask branch: stages 1-3)

where ``image_i`` / ``mask_i`` are the outputs of stage i of each branch; the summed feature
feeds the image branch's next stage and the decoder's skip connection. The mask branch runs on
its own (unsummed) features, and only its first ``k`` stages exist, so its cost is small
(``ef2`` adds conv1 and layer1 on one channel).

Mask input encoding: the 3D-Mask holds the camera depth ``s`` (metres) of masked pixels and 0
elsewhere; the branch sees the inverse depth ``mask_near_m / s`` clipped to [0, 1] (1 at
``mask_near_m`` or closer, towards 0 far away, exactly 0 where the mask is empty), the same
"near is large" parametrisation as the disparity the decoder predicts.

Output parametrisation (``DepthNetConfig.prior``, a departure from the paper): with ``"none"``
each disparity head's output is the disparity, as in the paper and Monodepth2. With ``"laser"``
the fused variants also take the laser-only depth ``P`` (3D-Mask + ground plane + a wall per
column, :func:`fusionmapping.data.laser_prior.laser_only_depth`) and each head predicts a
correction to it in logit space::

    disp_s = sigmoid(logit(disp(P)_s) + head_s(x))        disp(P)_s: P's disparity, area-averaged to scale s

The heads start at zero, so the untrained network returns ``P``: by default F_est copies the
laser where it has one and predicts the ground and the walls the laser implies elsewhere;
training learns where the image says otherwise (an L1 penalty on the correction,
``DepthLossConfig.prior_weight``, makes it pay for every departure, so it keeps the laser-only
depth wherever the image gives no strong reason to leave it).

With ``"confidence"`` each head predicts two maps instead: the network's own disparity ``o_s`` (as
without a prior) and a per-pixel confidence ``w_s`` in the laser-only depth, and returns their
blend in disparity::

    disp_s = w_s * disp(P)_s + (1 - w_s) * o_s      w_s = sigmoid(head_s(x)[1]), o_s = sigmoid(head_s(x)[0])

Nothing pulls ``w`` towards the prior: the losses decide per pixel which of the two depths to
trust, so the laser-only depth's errors (above an object's roof inside the 3D-Mask's band, a wall
where the street opens) are not pasted into the result wherever the image knows better. The
confidence heads start at ``w = 0.5``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..checkpoint_paths import FUSION_VARIANTS
from ..errors import CheckpointError, ConfigError
from .mobilenet import IMAGENET_MEAN, IMAGENET_STD, MobileNetV2, mobilenet_stage_channels
from .resnet import BLOCKS_PER_LAYER, ResNet, stage_channels
from .trunk import fold_batchnorm

EncoderName = Literal["resnet18", "resnet34", "mobilenetv2"]
ENCODERS: tuple[str, ...] = (*BLOCKS_PER_LAYER, "mobilenetv2")
FusionVariant = Literal["none", "ef1", "ef2", "ef3"]
FUSION_STAGES: dict[str, int] = {"none": 0, "ef1": 1, "ef2": 2, "ef3": 3}
"""How many encoder stages each variant fuses (stage boundaries in the module docstring)."""
DepthPrior = Literal["none", "laser", "confidence"]
DEPTH_PRIORS: tuple[str, ...] = ("none", "laser", "confidence")

MIN_INPUT_SIZE = 64
"""Smallest input side: the 1/32 features must be >= 2 pixels for reflection padding."""

DEPTH_CHECKPOINT_KIND = "fusionmapping.depth"
"""The ``kind`` of checkpoints holding a :class:`FusionDepthNet`."""


@dataclass(frozen=True)
class DepthNetConfig:
    """Architecture of F_est. Stored in every checkpoint, so a checkpoint rebuilds its own model."""

    fusion: FusionVariant = "ef2"
    """Early-fusion variant: ``none`` (Monodepth2 baseline), ``ef1``, ``ef2`` (the paper's pick), ``ef3``."""
    encoder: EncoderName = "resnet18"
    """Trunk of both branches: ResNet-18/34 (the paper's, Monodepth2's) or MobileNetV2 (far fewer
    FLOPs; ImageNet weights available offline, see :mod:`.pretrained`)."""
    width_mult: float = 1.0
    """Channel multiplier for encoder and decoder (1.0 = torchvision/Monodepth2 widths; 0.25 for tiny models)."""
    decoder_channels: tuple[int, int, int, int, int] = (16, 32, 64, 128, 256)
    """Decoder widths at 1/1, 1/2, 1/4, 1/8, 1/16 resolution before ``width_mult`` (Monodepth2's)."""
    num_scales: int = 4
    """Disparity outputs at 1, 1/2, 1/4, ... resolution (the loss uses all of them)."""
    min_depth_m: float = 0.1
    """Depth at disparity 1 (Monodepth2's ``min_depth``)."""
    max_depth_m: float = 100.0
    """Depth at disparity 0 (Monodepth2's ``max_depth``)."""
    init_depth_m: float | None = 10.0
    """Depth the untrained network predicts (disparity-head bias init); None: PyTorch's default
    bias, i.e. sigmoid 0.5 = 0.2 m as in Monodepth2, which starts every warp far off and trains
    slowly from scratch."""
    mask_near_m: float = 1.0
    """3D-Mask encoding: the branch sees ``clip(mask_near_m / depth, 0, 1)``, 0 where unmasked."""
    prior: DepthPrior = "none"
    """``none``: the heads predict disparity (the paper). ``laser``: they predict a logit-space
    correction to the laser-only depth, which the network returns untrained. ``confidence``: they
    predict their own disparity and a per-pixel weight of the laser-only depth, and blend the two
    (module docstring; fused variants only)."""
    confidence_offset: float = 0.0
    """With the confidence prior, at inference only (eval mode): added to the confidence logit, so
    ``w = sigmoid(head + offset)``. The confidence is learned on the training drives, where the
    network's own depth is at its best; on a drive it has not seen, the own depth is worse and a
    positive offset trusts the laser-only depth more. Chosen on the leave-one-drive-out table
    (``scripts/lodo.py``), never in training."""
    prior_outside_mask: bool = False
    """With the laser prior: correct it outside the 3D-Mask only. Each head's correction is scaled
    by the unmasked fraction of its pixel (area-averaged at coarser scales), so masked pixels keep
    the laser's depth in training as the pipeline keeps it at inference
    (``PipelineConfig.keep_laser_depth``), and no loss asks the network to change them."""
    height: int = 192
    """Input height the network is trained and run at (pixels; images are resized to it)."""
    width: int = 640
    """Input width the network is trained and run at (pixels)."""

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ConfigError(f"unknown encoder {self.encoder!r}; choose one of {list(ENCODERS)}")
        if self.fusion not in FUSION_STAGES:
            raise ConfigError(f"unknown fusion variant {self.fusion!r}; choose one of {list(FUSION_VARIANTS)}")
        if not 1 <= self.num_scales <= 5:
            raise ConfigError(f"num_scales must be in 1..5, got {self.num_scales}")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ConfigError(f"need 0 < min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")
        if self.width_mult <= 0:
            raise ConfigError(f"width_mult must be positive, got {self.width_mult}")
        if self.height < MIN_INPUT_SIZE or self.width < MIN_INPUT_SIZE:
            raise ConfigError(f"input resolution must be at least {MIN_INPUT_SIZE}x{MIN_INPUT_SIZE}, "
                              f"got {self.height}x{self.width}")
        if self.init_depth_m is not None and not self.min_depth_m < self.init_depth_m < self.max_depth_m:
            raise ConfigError(f"init_depth_m must lie in ({self.min_depth_m}, {self.max_depth_m}), "
                              f"got {self.init_depth_m}")
        if self.mask_near_m <= 0:
            raise ConfigError(f"mask_near_m must be positive, got {self.mask_near_m}")
        if self.prior not in DEPTH_PRIORS:
            raise ConfigError(f"unknown depth prior {self.prior!r}; choose one of {list(DEPTH_PRIORS)}")
        if self.uses_prior and self.fusion == "none":
            raise ConfigError(f"the {self.prior} prior is built from the 3D-Mask: it needs a fused variant (ef1/ef2/ef3), "
                              "not 'none'")
        if self.confidence_offset != 0 and self.prior != "confidence":
            raise ConfigError("confidence_offset shifts the confidence prior's weight: it needs prior='confidence'")
        if self.prior_outside_mask and self.prior != "laser":
            raise ConfigError("prior_outside_mask limits the laser prior's correction: it needs prior='laser'")

    @property
    def fusion_stages(self) -> int:
        return FUSION_STAGES[self.fusion]

    @property
    def uses_prior(self) -> bool:
        """Whether the network takes the laser-only depth (``prior`` laser or confidence)."""
        return self.prior != "none"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DepthNetConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise CheckpointError(f"depth model config has unknown fields {sorted(unknown)}")
        d = dict(d)
        if "decoder_channels" in d:
            d["decoder_channels"] = tuple(int(c) for c in d["decoder_channels"])
        return cls(**d)


@dataclass
class DepthOutput:
    """What F_est predicts. Index ``s`` is scale s, at 1/2**s of the input resolution."""

    disp: list[Tensor]
    """Sigmoid disparity per scale, (B, 1, H/2**s, W/2**s), in [0, 1]."""
    depth_m: list[Tensor]
    """Depth per scale, (B, 1, H/2**s, W/2**s), metres in [min_depth_m, max_depth_m]."""
    correction: list[Tensor] | None = None
    """With the laser prior: what each head adds to the prior's disparity logit, per scale,
    (B, 1, H/2**s, W/2**s) (with ``prior_outside_mask``, already scaled by the unmasked fraction);
    None otherwise."""
    own_disp: list[Tensor] | None = None
    """With the confidence prior: the network's own disparity per scale, (B, 1, H/2**s, W/2**s) in
    [0, 1]; None otherwise."""
    own_depth_m: list[Tensor] | None = None
    """With the confidence prior: the same as depth (metres); None otherwise."""
    confidence: list[Tensor] | None = None
    """With the confidence prior: the weight of the laser-only depth per pixel and scale,
    (B, 1, H/2**s, W/2**s) in [0, 1]; None otherwise."""

    @property
    def depth_full_m(self) -> Tensor:
        """(B, 1, H, W) depth at the input resolution (scale 0)."""
        return self.depth_m[0]


def disp_to_depth(disp: Tensor, min_depth_m: float, max_depth_m: float) -> Tensor:
    """Map a sigmoid output to depth, linearly in *inverse* depth (Monodepth2, "additional
    considerations"): disp 0 -> max_depth_m, disp 1 -> min_depth_m. Working in inverse depth
    spends the network's resolution where metric precision matters: close by."""
    min_disp, max_disp = 1.0 / max_depth_m, 1.0 / min_depth_m
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


def depth_to_disp(depth_m, min_depth_m: float, max_depth_m: float):
    """Inverse of :func:`disp_to_depth`, for a value or a tensor of depths (metres)."""
    min_disp, max_disp = 1.0 / max_depth_m, 1.0 / min_depth_m
    return (1.0 / depth_m - min_disp) / (max_disp - min_disp)


def corrected_disp(prior_disp: Tensor, correction: Tensor) -> Tensor:
    """The laser prior's parametrisation (module docstring): ``sigmoid(logit(prior_disp) + correction)``.

    ``prior_disp`` in (0, 1) and ``correction`` (a head's output, logit units) share one shape."""
    return torch.sigmoid(torch.logit(prior_disp, eps=1e-6) + correction)


def blended_disp(prior_disp: Tensor, own_disp: Tensor, confidence: Tensor) -> Tensor:
    """The confidence prior's blend (module docstring): ``w * prior_disp + (1 - w) * own_disp``,
    all (B, 1, H, W) in [0, 1]."""
    return confidence * prior_disp + (1.0 - confidence) * own_disp


def encode_mask(mask_depth_m: Tensor, near_m: float) -> Tensor:
    """3D-Mask depth (metres, 0 = unmasked) -> the mask branch input: ``clip(near_m / s, 0, 1)``."""
    valid = mask_depth_m > 0
    inv = near_m / torch.where(valid, mask_depth_m, torch.ones_like(mask_depth_m))
    return torch.where(valid, inv.clamp(max=1.0), torch.zeros_like(mask_depth_m))


def make_trunk(encoder: str, *, in_channels: int, width_mult: float, num_stages: int = 5) -> ResNet | MobileNetV2:
    """A five-stage trunk (``stage(i, x)`` halves the resolution i times) of the named encoder."""
    if encoder == "mobilenetv2":
        return MobileNetV2(in_channels=in_channels, width_mult=width_mult, num_stages=num_stages)
    return ResNet(encoder, in_channels=in_channels, width_mult=width_mult, num_stages=num_stages)  # type: ignore[arg-type]


class FusionEncoder(nn.Module):
    """Image trunk with a 3D-Mask trunk of the same kind summed in after each of the first
    ``fusion_stages`` stages."""

    def __init__(self, encoder: str, *, width_mult: float, fusion_stages: int):
        super().__init__()
        self.fusion_stages = fusion_stages
        self.channels = (mobilenet_stage_channels(width_mult) if encoder == "mobilenetv2"
                         else stage_channels(width_mult))
        self.image = make_trunk(encoder, in_channels=3, width_mult=width_mult)
        self.mask = (make_trunk(encoder, in_channels=1, width_mult=width_mult, num_stages=fusion_stages)
                     if fusion_stages > 0 else None)

    def forward(self, image: Tensor, mask: Tensor | None) -> list[Tensor]:
        """``image`` (B, 3, H, W) normalised, ``mask`` (B, 1, H, W) encoded -> 5 stage features."""
        feats = []
        x, m = image, mask
        for i in range(1, 6):
            x = self.image.stage(i, x)  # (B, c_i, H/2**i, W/2**i)
            if i <= self.fusion_stages:
                m = self.mask.stage(i, m)  # same shape as x
                x = x + m  # early fusion i
            feats.append(x)
        return feats


class ConvELU(nn.Module):
    """3x3 conv (reflection padding) + ELU: the decoder's building block."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 3, padding=1, padding_mode="reflect")
        self.act = nn.ELU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.conv(x))


class DepthDecoder(nn.Module):
    """Upsampling decoder with skip connections; a disparity head at each output scale.

    Level i (4 .. 0) works at 1/2**i of the input: it convolves the coarser features, upsamples
    them to the size of encoder stage i (the input size for i = 0), concatenates that stage's
    features as the skip and convolves again. Levels 0 .. num_scales-1 emit ``head_channels``
    logit maps (:class:`FusionDepthNet` turns them into a disparity as its prior says).
    """

    def __init__(self, enc_channels: tuple[int, ...], dec_channels: tuple[int, ...], num_scales: int,
                 head_channels: int = 1):
        super().__init__()
        self.num_scales = num_scales
        self.upconv_a = nn.ModuleList()
        self.upconv_b = nn.ModuleList()
        for i in range(5):
            in_a = enc_channels[4] if i == 4 else dec_channels[i + 1]
            in_b = dec_channels[i] + (enc_channels[i - 1] if i > 0 else 0)
            self.upconv_a.append(ConvELU(in_a, dec_channels[i]))
            self.upconv_b.append(ConvELU(in_b, dec_channels[i]))
        self.disp_heads = nn.ModuleList(
            nn.Conv2d(dec_channels[s], head_channels, 3, padding=1, padding_mode="reflect") for s in range(num_scales)
        )

    def forward(self, feats: list[Tensor], image_size: tuple[int, int], scales: int | None = None) -> list[Tensor]:
        """The head outputs of scales ``0 .. scales - 1`` (default: all ``num_scales``), each
        (B, head_channels, H/2**s, W/2**s) in logit units; inference needs only scale 0, and skips
        the coarser heads."""
        scales = self.num_scales if scales is None else min(int(scales), self.num_scales)
        heads: list[Tensor] = [None] * scales  # type: ignore[list-item]
        x = feats[4]  # (B, c5, H/32, W/32)
        for i in range(4, -1, -1):
            x = self.upconv_a[i](x)
            size = feats[i - 1].shape[-2:] if i > 0 else image_size
            x = F.interpolate(x, size=size, mode="nearest")  # (B, d_i, H/2**i, W/2**i)
            if i > 0:
                x = torch.cat([x, feats[i - 1]], dim=1)
            x = self.upconv_b[i](x)
            if i < scales:
                heads[i] = self.disp_heads[i](x)  # (B, head_channels, H/2**i, W/2**i)
        return heads


class FusionDepthNet(nn.Module):
    """F_est(M_t, 3D-Mask_t) -> depth at ``config.num_scales`` scales. Fully convolutional: any
    batch size, any resolution of at least 64x64, multiple of 32 or not (the one in ``config`` is
    what it was trained at)."""

    # ImageNet-ish statistics Monodepth2 normalises ResNet inputs with (kept so torchvision
    # weights fit); MobileNetV2 gets the per-channel ImageNet statistics its weights expect.
    IMAGE_MEAN = 0.45
    IMAGE_STD = 0.225

    def __init__(self, config: DepthNetConfig):
        super().__init__()
        self.config = config
        mean, std = ((IMAGENET_MEAN, IMAGENET_STD) if config.encoder == "mobilenetv2"
                     else ((self.IMAGE_MEAN,) * 3, (self.IMAGE_STD,) * 3))
        self.register_buffer("image_mean", torch.tensor(mean).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(std).reshape(1, 3, 1, 1), persistent=False)
        dec = tuple(max(8, int(round(c * config.width_mult))) for c in config.decoder_channels)
        self.encoder = FusionEncoder(config.encoder, width_mult=config.width_mult,
                                     fusion_stages=config.fusion_stages)
        self.decoder = DepthDecoder(self.encoder.channels, dec, config.num_scales,
                                    head_channels=2 if config.prior == "confidence" else 1)
        if config.prior == "laser":  # zero correction: the untrained network returns the prior
            for head in self.decoder.disp_heads:
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)
        elif config.init_depth_m is not None:  # channel 0: the own disparity
            disp = depth_to_disp(config.init_depth_m, config.min_depth_m, config.max_depth_m)
            for head in self.decoder.disp_heads:
                nn.init.constant_(head.bias[:1], math.log(disp / (1.0 - disp)))  # sigmoid^-1
        if config.prior == "confidence":  # channel 1: the confidence, 0.5 everywhere untrained
            for head in self.decoder.disp_heads:
                nn.init.zeros_(head.weight[1:])
                nn.init.zeros_(head.bias[1:])

    @property
    def uses_mask(self) -> bool:
        return self.config.fusion_stages > 0

    @property
    def _channels_last(self) -> bool:
        """Whether the weights are in NHWC memory format (``model.to(memory_format=torch.channels_last)``),
        judged by the first convolution's weight."""
        first = next(self.encoder.image.parameters())
        return first.is_contiguous(memory_format=torch.channels_last) and not first.is_contiguous()

    @property
    def uses_prior(self) -> bool:
        """Whether ``forward`` needs ``prior_depth_m`` (the laser-only depth)."""
        return self.config.uses_prior

    def forward(self, image: Tensor, mask_depth_m: Tensor | None = None, *, prior_depth_m: Tensor | None = None,
                scales: int | None = None) -> DepthOutput:
        """Predict depth.

        Args:
            image: (B, 3, H, W) RGB in [0, 1].
            mask_depth_m: (B, 1, H, W) 3D-Mask depth in metres, 0 where unmasked. Required by
                the fused variants, ignored by ``none``.
            prior_depth_m: (B, 1, H, W) laser-only depth in metres (positive everywhere).
                Required when ``config.prior == "laser"``, ignored otherwise.
            scales: predict scales ``0 .. scales - 1`` only (default all ``config.num_scales``:
                training's multi-scale loss); ``1`` for inference.
        """
        if image.ndim != 4 or image.shape[1] != 3 or min(image.shape[-2:]) < MIN_INPUT_SIZE:
            raise ValueError(f"image must be (B, 3, H, W) with H, W >= {MIN_INPUT_SIZE}, got {tuple(image.shape)}")
        mask = None
        if self.uses_mask:
            if mask_depth_m is None:
                raise ValueError(f"fusion variant {self.config.fusion!r} needs mask_depth_m")
            if mask_depth_m.shape != (image.shape[0], 1, *image.shape[2:]):
                raise ValueError(f"mask_depth_m must be {(image.shape[0], 1, *image.shape[2:])}, "
                                 f"got {tuple(mask_depth_m.shape)}")
            mask = encode_mask(mask_depth_m, self.config.mask_near_m)  # (B, 1, H, W)
        c = self.config
        prior_disp = free = None
        if self.uses_prior:
            if prior_depth_m is None or prior_depth_m.shape != mask_depth_m.shape:
                raise ValueError(f"prior {c.prior!r} needs prior_depth_m of shape {tuple(mask_depth_m.shape)}, got "
                                 f"{None if prior_depth_m is None else tuple(prior_depth_m.shape)}")
            prior_disp = self._prior_disp(prior_depth_m)
            if c.prior_outside_mask:
                free = (mask_depth_m <= 0).to(prior_disp.dtype)                # (B, 1, H, W): 1 outside the mask
        x = (image - self.image_mean) / self.image_std
        if self._channels_last:
            # model.to(memory_format=torch.channels_last): feed NHWC too (much faster oneDNN
            # convolutions and max-pooling on CPUs)
            x = x.contiguous(memory_format=torch.channels_last)
            mask = mask.contiguous(memory_format=torch.channels_last) if mask is not None else None
        feats = self.encoder(x, mask)
        heads = self.decoder(feats, image.shape[-2:], scales)                  # per scale (B, 1 or 2, h, w)
        # under torch.autocast (training's --precision bf16) the heads come out in bfloat16: the
        # disparities and depths are computed from them in float32 (a no-op otherwise)
        heads = [h.float() for h in heads]
        out = DepthOutput(disp=[], depth_m=[])
        if c.prior == "none":
            out.disp = [torch.sigmoid(h) for h in heads]
        elif c.prior == "laser":
            if free is not None:  # area-averaged to each scale
                heads = [h * F.interpolate(free, size=h.shape[-2:], mode="area") for h in heads]
            out.correction = heads
            out.disp = [corrected_disp(F.interpolate(prior_disp, size=h.shape[-2:], mode="area"), h) for h in heads]
        else:  # confidence
            out.own_disp = [torch.sigmoid(h[:, :1]) for h in heads]
            out.own_depth_m = [disp_to_depth(o, c.min_depth_m, c.max_depth_m) for o in out.own_disp]
            offset = 0.0 if self.training else c.confidence_offset
            out.confidence = [torch.sigmoid(h[:, 1:] + offset) for h in heads]
            out.disp = [blended_disp(F.interpolate(prior_disp, size=o.shape[-2:], mode="area"), o, w)
                        for o, w in zip(out.own_disp, out.confidence)]
        out.depth_m = [disp_to_depth(d, c.min_depth_m, c.max_depth_m) for d in out.disp]
        return out

    def _prior_disp(self, prior_depth_m: Tensor) -> Tensor:
        c = self.config
        return depth_to_disp(prior_depth_m.clamp(c.min_depth_m, c.max_depth_m), c.min_depth_m, c.max_depth_m)

    def correct_depth(self, prior_depth_m: Tensor, correction: Tensor) -> Tensor:
        """Apply a scale-0 correction (``DepthOutput.correction[0]``, (B, 1, h, w)) to a laser-only
        depth of any resolution, (B, 1, H, W) metres -> (B, 1, H, W) metres.

        The correction is resized bilinearly to (H, W) and added to the prior's disparity logit
        exactly as the heads do at network resolution, so at (h, w) this returns the network's own
        depth. At the image's resolution the laser-only depth keeps what the network-resolution one
        blurs (band edges, thin masked segments); the pipeline uses it there
        (``PipelineConfig.prior_resolution``)."""
        c = self.config
        if correction.shape[-2:] != prior_depth_m.shape[-2:]:
            correction = F.interpolate(correction, size=prior_depth_m.shape[-2:], mode="bilinear", align_corners=False)
        return disp_to_depth(corrected_disp(self._prior_disp(prior_depth_m), correction), c.min_depth_m, c.max_depth_m)

    def depth_from_prior(self, prior_depth_m: Tensor, out: DepthOutput) -> Tensor:
        """F_est's scale-0 output applied to a laser-only depth of any resolution, (B, 1, H, W)
        metres -> (B, 1, H, W) metres: the laser prior's correction (:meth:`correct_depth`), or
        the confidence prior's own disparity and weight, upsampled bilinearly and blended with the
        prior's disparity. At the network's resolution this returns its own depth; at the image's
        the laser-only depth keeps the band edges and thin segments the network's blurs
        (``PipelineConfig.prior_resolution``)."""
        c = self.config
        if c.prior == "laser":
            return self.correct_depth(prior_depth_m, out.correction[0])
        if c.prior != "confidence":
            raise ValueError(f"depth_from_prior needs a network with a prior, not prior={c.prior!r}")
        size = prior_depth_m.shape[-2:]
        own, w = out.own_disp[0], out.confidence[0]
        if own.shape[-2:] != size:
            own = F.interpolate(own, size=size, mode="bilinear", align_corners=False)
            w = F.interpolate(w, size=size, mode="bilinear", align_corners=False)
        return disp_to_depth(blended_disp(self._prior_disp(prior_depth_m), own, w), c.min_depth_m, c.max_depth_m)

    # -- inference -------------------------------------------------------------------------

    batchnorm_folded: bool = False
    """Whether :meth:`fold_batchnorm` ran: such a model only predicts (no training, no saving)."""

    def fold_batchnorm(self) -> "FusionDepthNet":
        """Fold the encoder's batch norms into its convolutions, in place, for inference (the
        pipeline's networks; :func:`.trunk.fold_batchnorm`): the same predictions up to float
        rounding, one pass over every encoder feature map less. Needs eval mode; returns ``self``."""
        if self.training:
            raise RuntimeError("fold_batchnorm needs a model in eval mode (its batch norms use running statistics)")
        channels_last = self._channels_last
        fold_batchnorm(self.encoder)
        self.batchnorm_folded = True
        return self.to(memory_format=torch.channels_last) if channels_last else self

    def train(self, mode: bool = True) -> "FusionDepthNet":
        if mode and self.batchnorm_folded:
            raise RuntimeError("this F_est has its batch norms folded for inference (fold_batchnorm): it cannot be trained")
        super().train(mode)
        for module in self._frozen_modules():
            module.eval()
        return self

    # -- training ------------------------------------------------------------------------------

    frozen_image_stages: int = 0
    """How many stages of the image branch :meth:`freeze_image_stages` froze."""

    def freeze_image_stages(self, n: int) -> "FusionDepthNet":
        """Keep the first ``n`` stages of the image branch as they are in training (e.g. their
        ImageNet weights): their parameters stop requiring gradients and their batch norms stay in
        eval mode, normalising with the statistics they came with, through every ``train()``.
        Fewer weights fit to the few training drives; the 3D-Mask branch, the later stages and the
        decoder still learn. Returns ``self``."""
        stages = self.encoder.image.num_stages
        if not 0 <= n <= stages:
            raise ConfigError(f"can freeze 0 to {stages} image stages, not {n}")
        self.frozen_image_stages = n
        for module in self._frozen_modules():
            module.requires_grad_(False)
        return self.train(self.training)

    def _frozen_modules(self) -> list[nn.Module]:
        return [m for i in range(1, self.frozen_image_stages + 1) for m in self.encoder.image.stage_modules(i)]

    # -- checkpoints -------------------------------------------------------------------------

    def save_checkpoint(self, path: str | Path, *, step: int = 0,
                        optimizer_state: dict | None = None, extra: dict | None = None) -> None:
        """Write this model (config + weights) atomically to ``path``."""
        from ..checkpoint import save_checkpoint

        if self.batchnorm_folded:
            raise RuntimeError("this F_est has its batch norms folded for inference (fold_batchnorm): its weights "
                               "do not fit the architecture a checkpoint records")
        save_checkpoint(path, kind=DEPTH_CHECKPOINT_KIND, model_config=self.config.to_dict(),
                        model_state=self.state_dict(), step=step,
                        optimizer_state=optimizer_state, extra=extra)

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, map_location: str | torch.device = "cpu",
                        channels_last: bool = True) -> "FusionDepthNet":
        """Rebuild the model a depth checkpoint describes, with its weights, in eval mode."""
        return load_depth_checkpoint(path, map_location=map_location, channels_last=channels_last)[0]


def load_depth_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu",
                          channels_last: bool = True):
    """``(model, checkpoint)`` from a depth checkpoint; the model is in eval mode.

    ``channels_last`` keeps the weights in NHWC memory format (inputs are converted in
    ``forward``): same predictions up to float rounding, faster on CPUs, where NCHW
    max-pooling is particularly slow.
    """
    from ..checkpoint import load_checkpoint

    ckpt = load_checkpoint(path, kind=DEPTH_CHECKPOINT_KIND, map_location=map_location)
    model = FusionDepthNet(DepthNetConfig.from_dict(ckpt.model_config))
    try:
        model.load_state_dict(ckpt.model_state)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model config it carries ({e})") from None
    model = model.to(map_location).eval()
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model, ckpt
