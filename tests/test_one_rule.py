"""One copy of each rule: every place that applies a rule gets the same answer as its owner.

Each test here would have caught a drift that once happened: the viewer's band threshold
(0.04 against the pipeline's 0.02), two ``laser_config_for`` copies that sliced a 0.5-degree
synthetic laser at two resolutions, checkpoint names built by hand, depth caps written as 80.0.
"""

from __future__ import annotations

import inspect
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np

import fusionmapping as fm

ROOT = Path(__file__).resolve().parents[1]


def test_viewer_thresholds_are_the_pipelines():
    from fm_viewer.state import Thresholds

    cfg = fm.DiagnosticsConfig()
    th = Thresholds()
    assert (th.error_abs_m, th.error_rel, th.band_rel_residual) == (cfg.error_abs_m, cfg.error_rel,
                                                                    cfg.band_rel_residual)
    assert fm.PipelineConfig().diagnostics == cfg


def test_viewer_labels_are_the_diagnostics_labels():
    from fm_viewer.state import Thresholds
    from fm_viewer.state import label_points as viewer_label_points
    from fusionmapping.evaluation.diagnostics import label_points
    from fusionmapping.result import PointErrors

    rng = np.random.default_rng(0)
    n = 4000
    pts = rng.uniform(-40, 40, (n, 3)).astype(np.float32)
    err = rng.uniform(0, 3, n).astype(np.float32)
    err[::17] = np.nan
    band = rng.random((50, 60)) > 0.5
    uv = np.stack([rng.integers(0, 60, n), rng.integers(0, 50, n)], axis=1)
    errors = PointErrors(error_m=err, bev_m=err.copy(), height_m=err.copy())
    cfg = fm.DiagnosticsConfig()
    ref = label_points(errors, pts, uv, band, cfg)
    score = np.where(band[uv[:, 1], uv[:, 0]], 1.0, 0.0).astype(np.float32)
    got = viewer_label_points(err, np.linalg.norm(pts, axis=1), score, Thresholds())
    assert ref[0].any() and ref[1].any()
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])


def test_one_laser_config_for_everywhere():
    """A synthetic sequence made with a 0.5-degree laser is sliced at 0.5 degrees by the
    pipeline, the bench and ``fm.laser_config_for`` alike."""
    from fusionmapping.data import laser
    from fusionmapping.evaluation.bench import BenchContext

    meta = {"lidar_height_m": 1.5, "laser_height_m": 0.9, "laser_resolution_deg": 0.5, "laser_fov_deg": 180.0}
    seq = SimpleNamespace(synth_meta=meta)
    want = laser.laser_config_for(seq)
    assert (want.ground_z_velo_m, want.laser_height_m, want.resolution_deg, want.fov_deg) == (-1.5, 0.9, 0.5, 180.0)
    assert fm.laser_config_for is laser.laser_config_for
    assert fm.Pipeline(None, None).laser_config(seq) == want
    assert BenchContext(seq, 0, 1).laser_config() == want


def test_platform_ground_has_one_value():
    assert fm.LaserConfig().ground_z_velo_m == fm.KITTI_GROUND_Z_VELO_M
    assert fm.LaserConfig().ground_slope_velo == fm.KITTI_GROUND_SLOPE_VELO
    pipe = fm.Pipeline(None, None, config=fm.PipelineConfig(laser=fm.LaserConfig(ground_z_velo_m=None)))
    no_plane = SimpleNamespace(plane_z_velo_m=float("nan"))
    assert pipe.ground_plane(SimpleNamespace(synth_meta=None), no_plane) == fm.GroundPlane(
        fm.KITTI_GROUND_Z_VELO_M, *fm.KITTI_GROUND_SLOPE_VELO)
    # a synthetic platform's ground is flat
    assert fm.laser_config_for(SimpleNamespace(synth_meta={"lidar_height_m": 1.5})).ground_slope_velo == (0.0, 0.0)


def test_depth_cap_has_one_value():
    from fm_viewer.panels import depth_panel
    from fusionmapping.data.laser_prior import laser_only_depth
    from fusionmapping.evaluation import metrics
    from fusionmapping.evaluation.diagnostics import crop_map_to_view

    assert metrics.MAX_DEPTH_M == fm.MAX_DEPTH_M
    assert fm.PipelineConfig().max_depth_m == fm.MAX_DEPTH_M
    defaults = [inspect.signature(f).parameters["max_depth_m"].default
                for f in (metrics.depth_metrics, crop_map_to_view, depth_panel, laser_only_depth)]
    assert defaults == [fm.MAX_DEPTH_M] * len(defaults)


def test_map_margin_and_pseudo_lidar_near_limit_have_one_value():
    from fusionmapping.defaults import MAP_MARGIN_PX, MIN_PSEUDO_LIDAR_DEPTH_M
    from fusionmapping.evaluation.diagnostics import crop_map_to_view
    from fusionmapping.pipeline import backproject_depth
    from fusionmapping.train.refine import TrainRefineConfig

    assert inspect.signature(crop_map_to_view).parameters["margin_px"].default == MAP_MARGIN_PX
    assert fm.DiagnosticsConfig().map_margin_px == TrainRefineConfig().map_margin_px == MAP_MARGIN_PX
    assert inspect.signature(backproject_depth).parameters["min_depth_m"].default == MIN_PSEUDO_LIDAR_DEPTH_M
    assert fm.PipelineConfig().min_depth_m == MIN_PSEUDO_LIDAR_DEPTH_M


def test_checkpoint_names_come_from_one_function(tmp_path):
    from fm_viewer.config import available_variants
    from fm_viewer.record import RecordConfig, default_variant
    from fusionmapping.evaluation.evaluate import EvalConfig, row_specs

    assert fm.checkpoint_path("depth", "ef2") == fm.WEIGHTS_DIR / "depth_ef2.pt"
    assert fm.default_refine_checkpoint("ef2") == fm.checkpoint_path("refine", "ef2")
    for v in ("none", "ef2"):
        fm.checkpoint_path("depth", v, tmp_path).write_bytes(b"")
    specs = {s.name: s for s in row_specs(EvalConfig(weights_dir=tmp_path))}
    assert specs["ef2"].depth_ckpt == fm.checkpoint_path("depth", "ef2", tmp_path) and not specs["ef2"].skipped
    assert specs["ef2+refine"].refine_ckpt == fm.checkpoint_path("refine", "ef2", tmp_path)
    assert specs["ef1"].skipped
    assert available_variants(tmp_path) == ["none", "ef2", "laser-only"]
    assert default_variant(RecordConfig(checkpoints_dir=tmp_path)) == "ef2"


# files of the training work (issue 14) that still build checkpoint names by hand
_PENDING: set[str] = set()


def test_no_checkpoint_name_is_built_by_hand():
    pattern = re.compile(r"""(depth|refine)_(\{|ef[123]\.pt|none\.pt)""")
    offenders = []
    for p in sorted([*ROOT.glob("fusionmapping/**/*.py"), *ROOT.glob("fm_viewer/*.py"), *ROOT.glob("scripts/*.py")]):
        rel = str(p.relative_to(ROOT))
        if rel in _PENDING or rel == "fusionmapping/checkpoint_paths.py":
            continue
        code = [ln for ln in p.read_text().splitlines() if not ln.lstrip().startswith(("#", '"', "'"))]
        offenders += [f"{rel}: {ln.strip()}" for ln in code if pattern.search(ln) and ("f\"" in ln or ".pt\"" in ln)]
    assert not offenders, "use fusionmapping.checkpoint_path:\n" + "\n".join(offenders)


def test_variant_names_have_one_list():
    import typing

    from fm_viewer.bench import BenchConfig
    from fm_viewer.config import AppConfig
    from fm_viewer.state import NO_MODEL
    from fusionmapping.evaluation.evaluate import ROWS
    from fusionmapping.models.depth import FusionVariant

    assert fm.VARIANTS == fm.FUSION_VARIANTS + (fm.LASER_ONLY,)
    assert typing.get_args(FusionVariant) == fm.FUSION_VARIANTS
    assert set(ROWS) == set(fm.VARIANTS) | {"ef2+refine"}
    for cls in (AppConfig, BenchConfig):       # the CLI choices (a Literal: tyro lists them in --help)
        choices = typing.get_args(typing.get_args(typing.get_type_hints(cls)["variant"])[0])
        assert choices == (NO_MODEL, *fm.VARIANTS), cls
