"""ResNet-18/34 in plain torch, with torchvision's parameter names.

torchvision does not import beside the CPU torch wheel here, and nothing can be downloaded, so
the encoder is written out (it is short). Parameter and buffer names follow
``torchvision.models.resnet`` exactly (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer2.0.downsample.0``, ...), so an ImageNet state dict saved by torchvision on another
machine loads with :func:`load_torchvision_state_dict` (its ``fc.*`` classifier is ignored).

The network is split into the five *stages* the fusion encoder taps (see
:data:`STAGE_NAMES`); :meth:`ResNet.stage` runs one of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Mapping

import torch
from torch import Tensor, nn

from ..errors import CheckpointError, ConfigError
from .trunk import StagedTrunk

ResNetName = Literal["resnet18", "resnet34"]

BLOCKS_PER_LAYER: dict[str, tuple[int, int, int, int]] = {
    "resnet18": (2, 2, 2, 2),
    "resnet34": (3, 4, 6, 3),
}

STAGE_NAMES: tuple[str, ...] = ("conv1+bn1+relu", "maxpool+layer1", "layer2", "layer3", "layer4")
"""The five stages, in order. Stage i (1-based) outputs features at 1/2**i of the input size."""


def stage_channels(width_mult: float = 1.0) -> tuple[int, int, int, int, int]:
    """Output channels of the five stages: (64, 64, 128, 256, 512) times ``width_mult``."""
    return tuple(_width(c, width_mult) for c in (64, 64, 128, 256, 512))  # type: ignore[return-value]


def _width(channels: int, width_mult: float) -> int:
    return max(8, int(round(channels * width_mult)))


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual connection (torchvision's ``BasicBlock``)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(StagedTrunk):
    """A ResNet trunk without the classifier, cut into five stages.

    Args:
        name: ``resnet18`` or ``resnet34``.
        in_channels: 3 for the image branch, 1 for the 3D-Mask branch.
        width_mult: channel multiplier (1.0 = torchvision's widths; 0.5 halves every layer).
        num_stages: build only the first ``num_stages`` stages (the mask branch of ``ef2``
            needs two); later stages are simply absent, so they cost nothing.
    """

    def __init__(self, name: ResNetName = "resnet18", *, in_channels: int = 3,
                 width_mult: float = 1.0, num_stages: int = 5):
        super().__init__()
        if name not in BLOCKS_PER_LAYER:
            raise ConfigError(f"unknown encoder {name!r}; choose one of {sorted(BLOCKS_PER_LAYER)}")
        if not 1 <= num_stages <= 5:
            raise ConfigError(f"num_stages must be in 1..5, got {num_stages}")
        self.name = name
        self.num_stages = num_stages
        self.channels = stage_channels(width_mult)[:num_stages]
        c = stage_channels(width_mult)
        self.conv1 = nn.Conv2d(in_channels, c[0], 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.relu = nn.ReLU(inplace=True)
        if num_stages >= 2:
            self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        blocks = BLOCKS_PER_LAYER[name]
        for i in range(1, num_stages):  # stage i+1 is layer i
            stride = 1 if i == 1 else 2
            layer = [BasicBlock(c[i - 1], c[i], stride)]
            layer += [BasicBlock(c[i], c[i]) for _ in range(blocks[i - 1] - 1)]
            self.add_module(f"layer{i}", nn.Sequential(*layer))
        self._init_weights()

    def _init_weights(self) -> None:
        # torchvision's init: Kaiming for convs, BN gamma 1 / beta 0.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def stage(self, index: int, x: Tensor) -> Tensor:
        """Run stage ``index`` (1-based, see :data:`STAGE_NAMES`) on the previous stage's output."""
        if index == 1:
            return self.relu(self.bn1(self.conv1(x)))  # (B, c1, H/2, W/2)
        if index == 2:
            return self.layer1(self.maxpool(x))  # (B, c2, H/4, W/4)
        return getattr(self, f"layer{index - 1}")(x)  # (B, c_i, H/2**i, W/2**i)

    def stage_modules(self, index: int) -> list[nn.Module]:
        return [self.conv1, self.bn1] if index == 1 else [getattr(self, f"layer{index - 1}")]


def load_torchvision_state_dict(model: ResNet, state: Mapping[str, Tensor] | str | Path, *,
                                source: str | None = None) -> list[str]:
    """Copy a torchvision ResNet state dict into ``model``.

    ``state`` is a state dict or the path of a file holding one (``torch.save(resnet.state_dict())``,
    read with ``weights_only=True``; a dict with a ``state_dict`` entry is unwrapped). The
    classifier (``fc.*``) and the keys of any stage ``model`` does not have are ignored. Any
    other unexpected or missing key, or a shape mismatch (e.g. ``width_mult != 1``), raises
    :class:`CheckpointError` naming the file.

    Returns the keys that were ignored.
    """
    where = str(source if source is not None else (state if isinstance(state, (str, Path)) else "state dict"))
    if isinstance(state, (str, Path)):
        path = Path(state)
        if not path.is_file():
            raise CheckpointError(f"{path}: encoder weights file does not exist")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unpickling failure means "not a state dict"
            raise CheckpointError(f"{path}: not a torch state dict ({type(e).__name__}: {e})") from None
        if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
            state = state["state_dict"]
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{where}: expected a state dict (mapping of names to tensors), "
                              f"got {type(state).__name__}")
    own = model.state_dict()
    ignored = [k for k in state if k not in own]
    unknown = [k for k in ignored if not k.startswith("fc.") and not _belongs_to_missing_stage(k, model)]
    if unknown:
        raise CheckpointError(f"{where}: not a torchvision {model.name} state dict; unexpected keys "
                          f"{unknown[:5]}{' ...' if len(unknown) > 5 else ''}")
    missing = [k for k in own if k not in state]
    if missing:
        raise CheckpointError(f"{where}: missing keys for {model.name}: {missing[:5]}"
                          f"{' ...' if len(missing) > 5 else ''}")
    new_state = {}
    for k, v in own.items():
        w = state[k]
        if not isinstance(w, Tensor):
            raise CheckpointError(f"{where}: {k} is not a tensor")
        if w.shape != v.shape:
            raise CheckpointError(f"{where}: {k} has shape {tuple(w.shape)}, the model needs {tuple(v.shape)} "
                              f"(width_mult must be 1.0 to load torchvision weights)")
        new_state[k] = w.to(v.dtype)
    model.load_state_dict(new_state)
    return ignored


def _belongs_to_missing_stage(key: str, model: ResNet) -> bool:
    head = key.split(".", 1)[0]
    return head.startswith("layer") and head[5:].isdigit() and int(head[5:]) >= model.num_stages
