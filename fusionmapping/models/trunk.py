"""The contract of the fusion encoder's trunks (:mod:`.resnet`, :mod:`.mobilenet`): five stages,
each halving the resolution, run one at a time so the 3D-Mask branch can be summed in between."""

from __future__ import annotations

from torch import Tensor, nn


class StagedTrunk(nn.Module):
    """A trunk cut into stages: subclasses set ``num_stages`` and implement :meth:`stage`."""

    num_stages: int

    def stage(self, index: int, x: Tensor) -> Tensor:
        """Run stage ``index`` (1-based) on the previous stage's output: (B, c_i, H/2**i, W/2**i)."""
        raise NotImplementedError

    def stage_modules(self, index: int) -> list[nn.Module]:
        """The modules holding stage ``index``'s (1-based) weights and batch-norm statistics."""
        raise NotImplementedError

    def forward(self, x: Tensor) -> list[Tensor]:
        """All stage outputs, shallowest first."""
        feats = []
        for i in range(1, self.num_stages + 1):
            x = self.stage(i, x)
            feats.append(x)
        return feats


def fold_batchnorm(module: nn.Module) -> int:
    """Fold each eval-mode ``BatchNorm2d`` of ``module`` into the convolution it follows, in
    place, for inference; returns how many were folded.

    ``BN(conv(x)) = conv'(x)`` with the weights scaled by ``gamma / sqrt(var + eps)`` and a bias
    (``torch.nn.utils.fusion.fuse_conv_bn_eval``): the same output up to float rounding, one pass
    over each feature map less. The pairs are adjacent ``(Conv2d, BatchNorm2d)`` of an
    ``nn.Sequential`` (:mod:`.mobilenet`, ResNet downsampling) and the ``conv<i>`` / ``bn<i>``
    attributes of one module (torchvision's names, which :mod:`.resnet` keeps); the folded
    batch norms become ``nn.Identity``. The result cannot be trained or saved as the original
    architecture.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    def fits(conv: nn.Module, bn: nn.Module) -> bool:
        return isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and not bn.training

    folded = 0
    for parent in list(module.modules()):
        names = list(parent._modules)
        if isinstance(parent, nn.Sequential):
            pairs = list(zip(names, names[1:]))
        else:
            pairs = [(n, "bn" + n[4:]) for n in names if n.startswith("conv") and "bn" + n[4:] in parent._modules]
        for conv_name, bn_name in pairs:
            conv, bn = parent._modules[conv_name], parent._modules[bn_name]
            if fits(conv, bn):
                parent._modules[conv_name] = fuse_conv_bn_eval(conv, bn)
                parent._modules[bn_name] = nn.Identity()
                folded += 1
    return folded
