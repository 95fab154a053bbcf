"""Where checkpoints live and what they are called: ``depth_<variant>.pt``, ``refine_<variant>.pt``.

The one rule for checkpoint file names (imports nothing heavy, so the viewer's recorder and the
command-line checks use it without torch). A folder of checkpoints (the shipped weights,
``--checkpoints-dir``, a training run's export) holds one ``depth_<variant>.pt`` per F_est fusion
variant and one ``refine_<variant>.pt`` per F_refine trained behind that variant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
"""Shipped checkpoints: ``depth_<variant>.pt`` and ``refine_ef2.pt``."""

FUSION_VARIANTS: tuple[str, ...] = ("none", "ef1", "ef2", "ef3")
"""F_est's fusion variants (paper Table I): no 3D-Mask branch, then the mask branch summed in after
encoder stage 1, stages 1-2 and stages 1-3 (:mod:`fusionmapping.models.depth`)."""
LASER_ONLY = "laser-only"
"""The network-free baseline (depth from the 3D-Mask and a ground plane)."""
VARIANTS: tuple[str, ...] = FUSION_VARIANTS + (LASER_ONLY,)
"""Every variant a pipeline can run, in the paper's order."""

CheckpointKind = Literal["depth", "refine"]
"""``depth``: an F_est checkpoint; ``refine``: an F_refine checkpoint."""

_KINDS: tuple[str, ...] = ("depth", "refine")


def checkpoint_path(kind: CheckpointKind, variant: str, folder: str | Path | None = None) -> Path:
    """``folder / f"{kind}_{variant}.pt"``; ``folder`` None = the shipped weights (:data:`WEIGHTS_DIR`).

    ``variant`` is the F_est fusion variant (none, ef1, ef2, ef3); for ``refine`` the variant
    F_refine was trained behind.
    """
    if kind not in _KINDS:
        raise ValueError(f"checkpoint kind must be one of {_KINDS}, got {kind!r}")
    return (WEIGHTS_DIR if folder is None else Path(folder)) / f"{kind}_{variant}.pt"
