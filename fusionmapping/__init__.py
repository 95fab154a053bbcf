"""FusionMapping: depth prediction from a monocular image and a 2D laser scan.

The public API. Everything the viewer, the recorder and user scripts need is exported here;
names resolve lazily on first use, so ``import fusionmapping`` stays cheap (no torch, no Open3D
until a name that needs them is touched).

    >>> import fusionmapping as fm
    >>> seq = fm.open_sequence(*fm.default_sequence())
    >>> result = fm.Pipeline.from_checkpoints(config=fm.PipelineConfig()).process(seq, 10)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS: dict[str, str] = {
    # contracts
    "FusionMappingError": "fusionmapping.errors",
    "DataError": "fusionmapping.errors",
    "ConfigError": "fusionmapping.errors",
    "CheckpointError": "fusionmapping.errors",
    "OutputError": "fusionmapping.errors",
    "frame_out_of_range": "fusionmapping.errors",
    "bad_frame_spec": "fusionmapping.errors",
    "no_frame_selected": "fusionmapping.errors",
    "one_line": "fusionmapping.errors",
    "FusionResult": "fusionmapping.result",
    "FrameMetrics": "fusionmapping.result",
    "PSEUDO_LIDAR_STRIDE": "fusionmapping.defaults",
    "MAX_DEPTH_M": "fusionmapping.defaults",
    "PointErrors": "fusionmapping.result",
    "Sequence": "fusionmapping.data.types",
    "Frame": "fusionmapping.data.types",
    "Calibration": "fusionmapping.data.types",
    "LaserScan": "fusionmapping.data.types",
    "Mask3D": "fusionmapping.data.types",
    "LocalMap": "fusionmapping.data.types",
    # geometry and io
    "project": "fusionmapping.geometry",
    "backproject": "fusionmapping.geometry",
    "transform_points": "fusionmapping.geometry",
    "invert_T": "fusionmapping.geometry",
    "make_T": "fusionmapping.geometry",
    "cache_dir": "fusionmapping.io",
    "atomic_write": "fusionmapping.io",
    "atomic_write_json": "fusionmapping.io",
    "check_output_dir": "fusionmapping.io",
    "check_output_file": "fusionmapping.io",
    # data
    "open_sequence": "fusionmapping.data",
    "available_sequences": "fusionmapping.data",
    "describe": "fusionmapping.data",
    "readable_frames": "fusionmapping.data",
    "BagOptions": "fusionmapping.data.bag_index",
    "is_bag_path": "fusionmapping.data.bag_index",
    "open_bag": "fusionmapping.data.bag",
    "SequenceArgs": "fusionmapping.data.selection",
    "SequenceFramesArgs": "fusionmapping.data.selection",
    "resolve_sequence": "fusionmapping.data.selection",
    "open_selected": "fusionmapping.data.selection",
    "parse_frames": "fusionmapping.data.selection",
    "check_data_root": "fusionmapping.data.selection",
    "FRAME_SYNTAX": "fusionmapping.data.selection",
    "FrameSkips": "fusionmapping.data",
    "SynthConfig": "fusionmapping.data.synth",
    "generate": "fusionmapping.data.synth",
    "default_sequence": "fusionmapping.data.synth",
    "generate_with_stats": "fusionmapping.data.synth",
    # sensors (paper III-A/B inputs)
    "LaserConfig": "fusionmapping.data.laser",
    "extract_laser_scan": "fusionmapping.data.laser",
    "laser_config_for": "fusionmapping.data.laser",
    "KITTI_GROUND_Z_VELO_M": "fusionmapping.data.laser",
    "KITTI_GROUND_SLOPE_VELO": "fusionmapping.data.laser",
    "GroundPlane": "fusionmapping.data.laser",
    "MaskConfig": "fusionmapping.data.mask",
    "build_mask": "fusionmapping.data.mask",
    "OdometryConfig": "fusionmapping.odometry.kiss",
    "OdometryResult": "fusionmapping.odometry.kiss",
    "load_or_run_odometry": "fusionmapping.odometry.kiss",
    "LocalMapConfig": "fusionmapping.data.localmap",
    "build_local_map": "fusionmapping.data.localmap",
    # model, pipeline, diagnostics, metrics
    "Pipeline": "fusionmapping.pipeline",
    "PipelineConfig": "fusionmapping.pipeline",
    "WEIGHTS_DIR": "fusionmapping.checkpoint_paths",
    "checkpoint_path": "fusionmapping.checkpoint_paths",
    "VARIANTS": "fusionmapping.checkpoint_paths",
    "FUSION_VARIANTS": "fusionmapping.checkpoint_paths",
    "LASER_ONLY": "fusionmapping.checkpoint_paths",
    "default_depth_checkpoint": "fusionmapping.pipeline",
    "default_refine_checkpoint": "fusionmapping.pipeline",
    "SensorConfig": "fusionmapping.sensor_config",
    "load_sensor_config": "fusionmapping.sensor_config",
    "save_sensor_config": "fusionmapping.sensor_config",
    "with_sensor_config": "fusionmapping.sensor_config",
    "save_bin": "fusionmapping.cloud_io",
    "save_ply": "fusionmapping.cloud_io",
    "DiagnosticsConfig": "fusionmapping.evaluation.diagnostics",
    "band_score": "fusionmapping.evaluation.diagnostics",
    "label_errors": "fusionmapping.evaluation.diagnostics",
    "discontinuity_band": "fusionmapping.evaluation.diagnostics",
    "crop_map_to_view": "fusionmapping.evaluation.diagnostics",
    "KnnIndex": "fusionmapping.knn",
    "grid_neighbours": "fusionmapping.knn",
    "project_lidar_depth": "fusionmapping.evaluation.metrics",
    # presentation shared by the figures and the viewer's recordings
    "PALETTE": "fusionmapping.evaluation.figures",
    "boundary_polylines": "fusionmapping.evaluation.figures",
}

if TYPE_CHECKING:  # the same names, imported for type checkers (the lazy table above is what runs)
    from .checkpoint_paths import FUSION_VARIANTS, LASER_ONLY, VARIANTS, WEIGHTS_DIR, checkpoint_path
    from .cloud_io import save_bin, save_ply
    from .data import FrameSkips, available_sequences, describe, open_sequence, readable_frames
    from .data.bag import open_bag
    from .data.bag_index import BagOptions, is_bag_path
    from .data.laser import (
        KITTI_GROUND_SLOPE_VELO,
        KITTI_GROUND_Z_VELO_M,
        GroundPlane,
        LaserConfig,
        extract_laser_scan,
        laser_config_for,
    )
    from .data.localmap import LocalMapConfig, build_local_map
    from .data.mask import MaskConfig, build_mask
    from .data.selection import (
        FRAME_SYNTAX,
        SequenceArgs,
        SequenceFramesArgs,
        check_data_root,
        open_selected,
        parse_frames,
        resolve_sequence,
    )
    from .data.synth import SynthConfig, default_sequence, generate, generate_with_stats
    from .data.types import Calibration, Frame, LaserScan, LocalMap, Mask3D, Sequence
    from .defaults import MAX_DEPTH_M, PSEUDO_LIDAR_STRIDE
    from .errors import (
        CheckpointError,
        ConfigError,
        DataError,
        FusionMappingError,
        OutputError,
        bad_frame_spec,
        frame_out_of_range,
        no_frame_selected,
        one_line,
    )
    from .evaluation.diagnostics import DiagnosticsConfig, band_score, crop_map_to_view, discontinuity_band, label_errors
    from .evaluation.figures import PALETTE, boundary_polylines
    from .evaluation.metrics import project_lidar_depth
    from .geometry import backproject, invert_T, make_T, project, transform_points
    from .io import atomic_write, atomic_write_json, cache_dir, check_output_dir, check_output_file
    from .knn import KnnIndex, grid_neighbours
    from .odometry.kiss import OdometryConfig, OdometryResult, load_or_run_odometry
    from .pipeline import Pipeline, PipelineConfig, default_depth_checkpoint, default_refine_checkpoint
    from .result import FrameMetrics, FusionResult, PointErrors
    from .sensor_config import SensorConfig, load_sensor_config, save_sensor_config, with_sensor_config

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'fusionmapping' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # cache: the next access is a plain attribute
    return value


def __dir__() -> list[str]:
    return __all__
