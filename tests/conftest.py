"""Session-wide test data shared by several modules (generated once per test session).

``synth_small``: a 4-frame 416x128 synthetic urban sequence (KITTI odometry layout, 1024 LiDAR
columns, seed 3), as ``(data_root, sequence_id)``: the pipeline and evaluation tests run on it.
"""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def synth_small(tmp_path_factory) -> tuple[Path, str]:
    from fusionmapping.data.synth import SynthConfig, generate

    root = generate(SynthConfig(num_frames=4, seed=3, image_width=416, image_height=128, lidar_columns=1024),
                    tmp_path_factory.mktemp("synth_small"))
    return root, "00"
