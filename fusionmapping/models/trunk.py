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

    def forward(self, x: Tensor) -> list[Tensor]:
        """All stage outputs, shallowest first."""
        feats = []
        for i in range(1, self.num_stages + 1):
            x = self.stage(i, x)
            feats.append(x)
        return feats
