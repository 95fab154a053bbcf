"""``fusionmapping synth``: write a synthetic sequence (:mod:`fusionmapping.data.synth`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..errors import ConfigError
from ..io import check_output_dir
from .synth import DEFAULT_FRAMES, KITTI_HEIGHT, KITTI_WIDTH, SceneName, SynthConfig, generate_with_stats


@dataclass
class SynthArgs:
    """Generate a synthetic sequence in KITTI odometry layout (with dense depth, surface ids,
    a native planar 2D laser scan and ground-truth poses)."""

    out: Path
    """Data root to write into (``<out>/sequences/<id>/``, ``<out>/poses/<id>.txt``)."""
    scene: SceneName = "urban"
    """``urban`` (street, HDL-64E-like, 10 m/s) or ``indoor`` (corridors, VLP-16-like, 1 m/s)."""
    frames: int = DEFAULT_FRAMES
    """Number of frames (10 Hz)."""
    seed: int = 0
    """Seed of the layout, the path, the textures and the noise (same seed, same bytes)."""
    sequence_id: str = "00"
    """Sequence folder name under ``sequences/``."""
    width: int = KITTI_WIDTH
    """Image width in pixels (intrinsics scale with it)."""
    height: int = KITTI_HEIGHT
    """Image height in pixels (intrinsics scale with it)."""
    lidar_columns: int | None = None
    """3D LiDAR azimuth steps per revolution (default: 2083 urban, 1800 indoor)."""
    camera_sampling: Literal["adaptive", "exact"] = "adaptive"
    """``adaptive``: rays at even pixels and surface boundaries, exact plane depth in between
    (features under 2 px may be missed); ``exact``: one ray per pixel (slower)."""
    workers: int = 2
    """Processes rendering frames, this one included (the output does not depend on it; small
    sequences use one)."""


def main(argv: list[str] | None = None, prog: str = "fusionmapping synth") -> int:
    import tyro

    args = tyro.cli(SynthArgs, args=argv, prog=prog)
    config = SynthConfig(scene=args.scene, num_frames=args.frames, seed=args.seed, sequence_id=args.sequence_id,
                         image_width=args.width, image_height=args.height, lidar_columns=args.lidar_columns,
                         camera_sampling=args.camera_sampling)
    if args.workers < 1:
        raise ConfigError(f"--workers must be at least 1 (got {args.workers})")

    # upper estimate per frame: RGB + two 16-bit PNGs uncompressed, a 64-beam scan, the planar scan
    per_frame = args.width * args.height * (3 + 2 + 2) + (args.lidar_columns or 2083) * 64 * 16 + 64_000
    check_output_dir(args.out, need_bytes=args.frames * per_frame, what="synthetic sequence folder")
    root, st = generate_with_stats(config, args.out, workers=args.workers)
    seq = root / "sequences" / config.sequence_id
    print(f"wrote synthetic {config.scene} sequence {config.sequence_id}: {config.num_frames} frames "
          f"(seed {config.seed}) in {st.total_s:.1f} s")
    print(f"  speed:     {st.frames_per_s:.1f} frames/s written ({st.frames_s:.2f} s frame loop, "
          f"{st.processes} process{'es' if st.processes > 1 else ''}); "
          f"{st.num_frames / st.total_s:.1f} frames/s overall ({st.setup_s:.2f} s scene and renderer set-up)")
    print(f"  sequence:  {seq}")
    print(f"  poses:     {root / 'poses' / (config.sequence_id + '.txt')}")
    print(f"  open with: --data-root {root} --sequence {config.sequence_id}")
    return 0
