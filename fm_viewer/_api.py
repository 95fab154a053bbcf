"""The one place fm_viewer reaches into ``fusionmapping``: its public API and nothing else.

Names are resolved lazily from ``fusionmapping`` (whose ``__init__`` exports them), on first use,
so ``import fm_viewer`` does not pay for torch. ``_SOURCES`` lists what the viewer uses.
"""

from __future__ import annotations

import importlib
from typing import Any

# names the viewer uses -> the module that defines them (documentation; resolved via fusionmapping)
_SOURCES: dict[str, str] = {
    # contracts
    "FusionMappingError": "fusionmapping.errors",
    "DataError": "fusionmapping.errors",
    "ConfigError": "fusionmapping.errors",
    "CheckpointError": "fusionmapping.errors",
    "OutputError": "fusionmapping.errors",
    "frame_out_of_range": "fusionmapping.errors",         # record.py: one wording for frame ranges
    "bad_frame_spec": "fusionmapping.errors",
    "no_frame_selected": "fusionmapping.errors",
    "FusionResult": "fusionmapping.result",
    "FrameMetrics": "fusionmapping.result",
    "PSEUDO_LIDAR_STRIDE": "fusionmapping.defaults",   # record.py
    "Sequence": "fusionmapping.data.types",
    "Frame": "fusionmapping.data.types",
    "LaserScan": "fusionmapping.data.types",
    "Mask3D": "fusionmapping.data.types",
    "LocalMap": "fusionmapping.data.types",
    "Calibration": "fusionmapping.data.types",
    # geometry / io
    "project": "fusionmapping.geometry",
    "transform_points": "fusionmapping.geometry",
    "invert_T": "fusionmapping.geometry",
    "atomic_write_json": "fusionmapping.io",
    "check_output_dir": "fusionmapping.io",                # record.py, app.py: outputs checked before work
    "project_lidar_depth": "fusionmapping.metrics",
    "DiagnosticsConfig": "fusionmapping.diagnostics",
    "cache_dir": "fusionmapping.io",
    # data
    "open_sequence": "fusionmapping.data",
    "available_sequences": "fusionmapping.data",
    "FrameSkips": "fusionmapping.data",                    # record.py: unreadable frames skipped, counted
    "readable_frames": "fusionmapping.data",
    "default_sequence": "fusionmapping.data.synth",
    "SynthConfig": "fusionmapping.data.synth",
    "generate": "fusionmapping.data.synth",
    # sensors
    "LaserConfig": "fusionmapping.data.laser",
    "extract_laser_scan": "fusionmapping.data.laser",
    "MaskConfig": "fusionmapping.data.mask",
    "build_mask": "fusionmapping.data.mask",
    "OdometryConfig": "fusionmapping.odometry",
    "load_or_run_odometry": "fusionmapping.odometry",
    "LocalMapConfig": "fusionmapping.data.localmap",
    "build_local_map": "fusionmapping.data.localmap",
    # model
    "Pipeline": "fusionmapping.pipeline",
    "PipelineConfig": "fusionmapping.pipeline",  # also record.py (sessions)
    "WEIGHTS_DIR": "fusionmapping.pipeline",
    "default_depth_checkpoint": "fusionmapping.pipeline",  # record.py
    "default_refine_checkpoint": "fusionmapping.pipeline",  # record.py
}

_cache: dict[str, Any] = {}


def resolve(name: str) -> Any:
    """The object ``name`` from fusionmapping's public API (or its defining submodule)."""
    if name in _cache:
        return _cache[name]
    if name not in _SOURCES:
        raise AttributeError(f"fm_viewer._api does not know {name!r}; add it to _SOURCES")
    obj = getattr(importlib.import_module("fusionmapping"), name)
    _cache[name] = obj
    return obj


def available(name: str) -> bool:
    """Whether ``name`` can be imported now (parts of fusionmapping land at different times)."""
    try:
        resolve(name)
        return True
    except (ImportError, AttributeError):
        return False


def __getattr__(name: str) -> Any:  # module attribute access: _api.open_sequence(...)
    if name.startswith("__"):
        raise AttributeError(name)
    return resolve(name)
