"""Shared helpers of the fm-viewer tests: the shared small synthetic sequence and tiny checkpoints.

The sequence is ``_session_data``'s (generated once into the cache); the checkpoints are made
once per test session under pytest's base temp folder. They are untrained but real: tiny
``none`` / ``ef2`` depth networks and an ``ef2`` F_refine whose z-MLP bias is set so that
refinement lifts every point by a known amount (tilde PL_t = hat PL_t + REFINE_DZ_M), which
lets the tests tell the two clouds apart exactly.
"""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path

from _session_data import small_sequence

REFINE_DZ_M = 0.25


def synthetic_root() -> Path:
    """Data root of the shared 6-frame 416x128 synthetic sequence ``SEQ_ID`` (``_session_data``)."""
    return small_sequence()[0]


def tiny_checkpoints(base: Path) -> Path:
    """depth_none.pt, depth_ef2.pt and refine_ef2.pt (64x192 networks) under ``base``."""
    import torch

    from fusionmapping.checkpoint_paths import checkpoint_path
    from fusionmapping.models.depth import DepthNetConfig, FusionDepthNet
    from fusionmapping.models.refine import RefineConfig, RefineNet, save_refine_checkpoint

    out = base / "fm_viewer_ckpt"
    if (out / "refine_ef2.pt").exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    for variant in ("none", "ef2"):
        net = FusionDepthNet(DepthNetConfig(fusion=variant, width_mult=0.125, height=64, width=192))
        net.save_checkpoint(checkpoint_path("depth", variant, out))
    cfg = RefineConfig()
    ref = RefineNet(cfg)
    with torch.no_grad():   # tanh(b) * max_offset_z = REFINE_DZ_M, every point lifted by it
        ref.mlp_z[-1].bias.fill_(math.atanh(REFINE_DZ_M / cfg.max_offset_z_m))
    save_refine_checkpoint(out / "refine_ef2.pt", ref, extra={"depth_variant": "ef2", "depth_resolution": [64, 192]})
    return out


def wait_until(pred, timeout_s: float = 60.0) -> bool:
    """Poll ``pred`` every 20 ms until it holds (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run"]


def all_computed(app) -> bool:
    """Every frame of the open sequence is in the cache, with its Map_t (odometry done)."""
    op = app.opened
    if op is None or not op.source.poses_ready:
        return False
    vals = [op.worker.cache.peek(op.state.key(i)) for i in range(len(op.source.seq))]
    return all(v is not None and not getattr(getattr(v, "scene", None), "map_pending", False) for v in vals)
