"""Session-wide test data shared by several modules (generated once per test session).

``synth_small``: a 4-frame 416x128 synthetic urban sequence (KITTI odometry layout, 1024 LiDAR
columns, seed 3), as ``(data_root, sequence_id)``: the pipeline and evaluation tests run on it.

``synth_sequence(scene, frames, seed=0, width=160, height=48, lidar_columns=None)``: a synthetic
sequence for the sensor and diagnostics tests, each generated once per session into one data root
(None: the generator's LiDAR columns for that width).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest


@pytest.fixture(scope="session")
def synth_small(tmp_path_factory) -> tuple[Path, str]:
    from fusionmapping.data.synth import SynthConfig, generate

    root = generate(SynthConfig(num_frames=4, seed=3, image_width=416, image_height=128, lidar_columns=1024),
                    tmp_path_factory.mktemp("synth_small"))
    return root, "00"


@pytest.fixture(scope="session")
def synth_sequence(tmp_path_factory) -> Callable[..., tuple[Path, str]]:
    from fusionmapping.data.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("sensor_sequences")

    def make(scene: str, frames: int, seed: int = 0, width: int = 160, height: int = 48,
             lidar_columns: int | None = None) -> tuple[Path, str]:
        sid = f"{scene}_{frames}_{seed}_{width}x{height}_{lidar_columns or 'auto'}"
        if not (root / "sequences" / sid).is_dir():
            generate(SynthConfig(scene=scene, num_frames=frames, seed=seed, sequence_id=sid,
                                 image_width=width, image_height=height, lidar_columns=lidar_columns), root)
        return root, sid

    return make
