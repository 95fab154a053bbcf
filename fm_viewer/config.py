"""How the viewer runs (:class:`AppConfig`, ``fm-viewer``'s flags) and the pipelines it loads."""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Literal

import fusionmapping as fm


@dataclass
class AppConfig:
    """How the viewer runs. ``fm-viewer``'s flags are these fields (``fm_viewer.cli.ServeConfig``
    adds only which sequence to open); tests and the benchmark build it directly."""

    host: str = "127.0.0.1"
    """Address to bind (``0.0.0.0`` exposes the viewer to the network)."""
    port: int = 8080
    """Port to bind; when busy, the next free one is used (the printed URL is the real one)."""
    variant: Literal["no model", "none", "ef1", "ef2", "ef3", "laser-only"] | None = None
    """Initial fusion variant; default ``ef2`` with the shipped weights, else ``laser-only``."""
    refine: bool = True
    """Start with F_refine on (tilde PL_t)."""
    checkpoints: Path | None = None
    """Folder with ``depth_<variant>.pt`` and ``refine_<variant>.pt``; default: the shipped weights."""
    max_points: int = 60_000
    """Points per cloud sent to the browser (changeable in the page up to ``store_points``)."""
    store_points: int = 150_000
    """Points per cloud kept in the frame cache."""
    cache_mb: int = 1024
    """Memory budget of the frame cache."""
    workers: int = 1
    """Background threads computing frames ahead."""
    lookahead: int = 30
    """Frames computed ahead of the current one."""
    prefetch_all_max: int = 400
    """Sequences with at most this many frames are computed whole in the background."""
    fps: float = 10.0
    """Playback frame rate at speed 1."""
    emd: bool = False
    """Compute EMD per frame too (the slowest metric; see ``fusionmapping bench``); EFS is always computed."""
    laser_source: Literal["extracted", "native"] = "extracted"
    """2D laser scan: sliced from the Velodyne scan, or the synthetic planar scanner's own."""
    keep_laser_depth: bool = False
    """Fused variants: ``--keep-laser-depth`` shows the laser's depth over the 3D-Mask's pixels
    (``fusionmapping.PipelineConfig.keep_laser_depth``); default: what F_est itself predicts there."""
    sensor_config: Path | None = None
    """The sequence's sensor config file (What-if tab: loaded on open when it exists, Save writes it;
    ``fusionmapping.SensorConfig``); default ``sessions/sensors/<sequence>.json`` under the working folder."""
    bookmarks: Path | None = None
    """Bookmarks file; default ``sessions/bookmarks/<sequence>.json`` under the working folder."""
    sessions_dir: Path = Path("sessions")
    """Where the Record control writes sessions."""
    show_lidar: bool = False
    """Show the raw LiDAR layer from the start."""
    panel_width: int = 640
    """Width of the control panel (pixels)."""
    precision: Literal["float16", "float32"] = "float32"
    """Dtype of the point positions sent to the browser (viser's ``precision``; float16 halves
    the traffic, float32 keeps centimetres far from the origin)."""
    torch_threads: int | None = 1
    """Threads torch may use per worker (None: torch's default, one per core). One keeps a
    core free for drawing and the server, and avoids the threads contending on a small machine."""



def available_variants(checkpoints: Path | None) -> list[str]:
    """Variants with a depth checkpoint in ``checkpoints`` (shipped weights when None), plus
    ``laser-only`` (no network), in the paper's order."""
    out = []
    for v in fm.VARIANTS:
        if v == fm.LASER_ONLY or fm.checkpoint_path("depth", v, checkpoints).is_file():
            out.append(v)
    return out


def pipeline_factory(config: AppConfig) -> Callable[[str, bool], "fm.Pipeline"]:
    """variant, refine -> Pipeline (the checkpoints of ``config``; raises CheckpointError)."""
    base_cfg = fm.PipelineConfig(laser_source=config.laser_source, compute_emd=config.emd,
                                 keep_laser_depth=config.keep_laser_depth)
    loaded: dict[str, "fm.Pipeline"] = {}
    lock = threading.Lock()

    def make(variant: str, refine: bool) -> "fm.Pipeline":
        with lock:
            if variant not in loaded:
                if variant == fm.LASER_ONLY:
                    depth = None
                else:
                    depth = fm.checkpoint_path("depth", variant, config.checkpoints)
                    if not depth.is_file():
                        raise fm.CheckpointError(
                            f"{depth}: no depth checkpoint for variant {variant!r} (train one with "
                            f"`fusionmapping train-depth`, or pass --checkpoints DIR)")
                rck = fm.checkpoint_path("refine", variant, config.checkpoints)
                loaded[variant] = fm.Pipeline.from_checkpoints(
                    depth_ckpt=depth, refine_ckpt=rck if rck.is_file() else None,
                    config=replace(base_cfg, expected_variant=variant))
            pipe = loaded[variant]
        if refine == pipe.config.refine:
            return pipe
        return fm.Pipeline(pipe.depth_net, pipe.refine_net, config=replace(pipe.config, refine=refine),
                             depth_checkpoint=pipe.depth_checkpoint, refine_checkpoint=pipe.refine_checkpoint)

    return make
