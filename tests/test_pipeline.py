"""The per-frame pipeline on a small synthetic sequence: geometry, fallbacks, checkpoints, export."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fusionmapping.checkpoint_paths import checkpoint_path
from fusionmapping.cloud_io import read_bin, save_bin, save_ply
from fusionmapping.data.laser import LaserConfig
from fusionmapping.errors import CheckpointError
from fusionmapping.geometry import project, transform_points
from fusionmapping.models.depth import DepthNetConfig, FusionDepthNet
from fusionmapping.models.refine import RefineConfig, RefineNet, save_refine_checkpoint
from fusionmapping.pipeline import TIMED_STAGES, Pipeline, PipelineConfig


@pytest.fixture(scope="module")
def seq(synth_small):
    from fusionmapping.data import open_sequence

    return open_sequence(*synth_small)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    for fusion in ("ef1", "ef2"):
        FusionDepthNet(DepthNetConfig(fusion=fusion, width_mult=0.25, height=64, width=208)).save_checkpoint(
            checkpoint_path("depth", fusion, d))
    net = RefineNet(RefineConfig(hidden_xy=(16,), hidden_z=(16,)))
    with torch.no_grad():
        net.mlp_xy[-1].bias.fill_(0.5)      # a visible, known refinement: tanh(0.5) * 2 m in x and y
    save_refine_checkpoint(d / "refine_ef2.pt", net, extra={"depth_variant": "ef2", "depth_resolution": [64, 208]})
    save_refine_checkpoint(d / "refine_ef1.pt", net, extra={"depth_variant": "ef1", "depth_resolution": [64, 208]})
    return d


GT = PipelineConfig(pose_source="ground-truth", compute_emd=False)


@pytest.fixture(scope="module")
def ef2_result(seq, ckpts):
    """(pipeline, result of frame 2): ef2 + the known F_refine, ground-truth poses, stride 2."""
    pipe = Pipeline.from_checkpoints(depth_ckpt=ckpts / "depth_ef2.pt", refine_ckpt=ckpts / "refine_ef2.pt",
                                     config=PipelineConfig(pose_source="ground-truth", stride=2))
    return pipe, pipe.process(seq, 2)


def test_process_network_variant_back_projects_at_the_predicted_depth(seq, ef2_result):
    pipe, r = ef2_result
    H, W = seq.calib.height, seq.calib.width
    assert r.variant == "ef2" and pipe.network_size == (64, 208)
    assert r.depth_m.shape == (H, W) and r.depth_m.dtype == np.float32
    n = len(r.pl_hat_velo)
    assert n > 1000 and r.pl_uv.shape == (n, 2) and r.pl_tilde_velo.shape == (n, 3)
    assert (r.pl_uv[:, 0] % 2 == 0).all() and (r.pl_uv[:, 1] % 2 == 0).all()
    # hat PL_t re-projects onto the pixel it came from, at the predicted depth
    cam = transform_points(seq.calib.T_cam2_velo, r.pl_hat_velo.astype(np.float64))
    uv, z, ok = project(seq.calib.K, cam)
    assert ok.all()
    np.testing.assert_allclose(uv, r.pl_uv, atol=1e-3)
    np.testing.assert_allclose(z, r.depth_m[r.pl_uv[:, 1], r.pl_uv[:, 0]], rtol=1e-5)


def test_process_network_variant_refines_and_builds_map_t(ef2_result):
    pipe, r = ef2_result
    n = len(r.pl_hat_velo)
    # the known refinement: +2 tanh(0.5) m in x and y, z untouched
    np.testing.assert_allclose(r.pl_tilde_velo - r.pl_hat_velo, np.tile([2 * np.tanh(0.5), 2 * np.tanh(0.5), 0], (n, 1)),
                               atol=1e-5)
    assert r.local_map is not None and r.local_map.frame_indices == [2, 1, 0]
    assert any("3 scan(s) instead of 5" in s for s in r.notes)


def test_process_network_variant_errors_are_the_nearest_map_t_point_in_view(seq, ef2_result):
    pipe, r = ef2_result
    n = len(r.pl_hat_velo)
    # errors: distance to the nearest point of Map_t in the camera's view (brute force)
    from fusionmapping.evaluation.diagnostics import crop_map_to_view

    near = crop_map_to_view(r.local_map.points_velo, seq.calib, margin_px=pipe.config.diagnostics.map_margin_px)
    assert 0 < len(near) < len(r.local_map.points_velo)
    for cloud, e in ((r.pl_hat_velo, r.errors_hat), (r.pl_tilde_velo, r.errors_tilde)):
        # errors exist exactly for the points within Map_t's crop radius
        reach = np.linalg.norm(cloud, axis=1) <= r.local_map.crop_radius_m
        assert e.error_m.shape == (n,) and reach.mean() > 0.5
        np.testing.assert_array_equal(np.isfinite(e.error_m), reach)
        assert (e.bev_m[reach] <= e.error_m[reach] + 1e-5).all()
        some = np.random.default_rng(0).choice(np.flatnonzero(reach), 200, replace=False)
        brute = np.linalg.norm(cloud[some, None, :] - near[None, :, :], axis=2).min(axis=1)
        np.testing.assert_allclose(e.error_m[some], brute, atol=1e-4)
    assert r.long_tail.shape == (n,) and r.misaligned.dtype == bool and not (r.long_tail & r.misaligned).any()


def test_process_network_variant_band_and_labels_are_the_diagnostics(seq, ef2_result):
    pipe, r = ef2_result
    H, W = seq.calib.height, seq.calib.width
    # one band score image: the labels' band, and what the viewer's live slider thresholds; it is
    # computed on F_est's network-resolution output and is close to the band of the upsampled depth
    # (F_est's own, before the masked pixels take the laser's depth)
    import dataclasses

    from fusionmapping.evaluation.diagnostics import band_score, discontinuity_band, label_points

    full, net = pipe.predict_depths(r.frame, r.laser, seq)
    np.testing.assert_array_equal(full, r.depth_m)
    assert net.shape == pipe.network_size
    np.testing.assert_array_equal(r.band_score, band_score(net, pipe.config.diagnostics, image_size=(H, W)))
    band = r.band_score > pipe.config.diagnostics.band_rel_residual
    assert band.shape == (H, W)
    own, _ = Pipeline(pipe.depth_net, None, config=dataclasses.replace(pipe.config, keep_laser_depth=False)
                      ).predict_depths(r.frame, r.laser, seq)
    assert (band == discontinuity_band(own, pipe.config.diagnostics)).mean() > 0.95
    lt, ma = label_points(r.errors_hat, r.pl_hat_velo, r.pl_uv, r.band_score > pipe.config.diagnostics.band_rel_residual,
                          pipe.config.diagnostics)
    np.testing.assert_array_equal(lt, r.long_tail)
    np.testing.assert_array_equal(ma, r.misaligned)


def test_process_network_variant_metrics_and_timings(ef2_result):
    pipe, r = ef2_result
    m = r.metrics
    assert m.abs_rel is not None and 0 <= m.delta1 <= 1 and m.emd_hat is not None and m.efs_tilde is not None
    assert m.num_long_tail == int(r.long_tail.sum())
    assert {"load", "laser", "mask", "f_est", "backproject", "refine", "local_map", "band", "map_view", "errors",
            "labels", "metrics"} == set(r.timings_ms)


def test_an_untrained_network_with_the_laser_prior_predicts_the_laser_only_depth(seq, tmp_path):
    """The pipeline feeds a prior="laser" F_est the laser-only depth of the network-resolution
    3D-Mask, with the platform's ground: untrained, the network returns exactly that, and at the
    image size the laser-only depth of the image-resolution 3D-Mask (prior_resolution="image"),
    or the network's depth upsampled (prior_resolution="network")."""
    import dataclasses

    import torch.nn.functional as F

    from fusionmapping.data.laser_prior import laser_only_depth
    from fusionmapping.data.mask import build_mask

    torch.manual_seed(0)
    net = FusionDepthNet(DepthNetConfig(fusion="ef2", prior="laser", width_mult=0.25, height=64, width=208))
    net.save_checkpoint(tmp_path / "depth_ef2.pt")
    pipe = Pipeline.from_checkpoints(depth_ckpt=tmp_path / "depth_ef2.pt", refine_ckpt=None, config=GT)
    frame = seq[1]
    laser = pipe.laser_scan(frame, seq, [])
    calib = frame.calib.scaled(208, 64)
    expected = laser_only_depth(build_mask(laser, calib).depth_m, calib, pipe.ground_plane(seq, laser))
    full_depth, net_depth = pipe.predict_depths(frame, laser, seq)
    np.testing.assert_allclose(net_depth, expected, rtol=1e-4)
    assert (build_mask(laser, calib).depth_m > 0).any()
    at_image = laser_only_depth(build_mask(laser, frame.calib).depth_m, frame.calib, pipe.ground_plane(seq, laser))
    np.testing.assert_allclose(full_depth, at_image, rtol=1e-4)
    assert np.abs(full_depth - at_image).max() < 1e-3 * at_image.max()
    pipe.config = dataclasses.replace(GT, prior_resolution="network", keep_laser_depth=False)
    upsampled = 1.0 / F.interpolate(torch.from_numpy(1.0 / net_depth)[None, None], size=full_depth.shape,
                                    mode="bilinear", align_corners=False)[0, 0].numpy()
    np.testing.assert_allclose(pipe.predict_depths(frame, laser, seq)[0], upsampled, rtol=1e-5)
    assert np.abs(upsampled - at_image).max() > 1.0           # the two differ at the band edges


def test_a_fused_network_keeps_the_laser_depth_inside_the_3d_mask_when_asked(seq, ef2_result):
    """keep_laser_depth: the masked pixels of the image-resolution 3D-Mask take the mask's depth,
    the others F_est's; off (the default), F_est's depth everywhere."""
    import dataclasses

    pipe, r = ef2_result
    assert not pipe.config.keep_laser_depth
    masked = r.mask.depth_m > 0
    assert masked.sum() > 1000 and (~masked).sum() > 1000
    kept = Pipeline(pipe.depth_net, None, config=dataclasses.replace(pipe.config, keep_laser_depth=True))
    laser_inside, _ = kept.predict_depths(r.frame, r.laser, seq)
    np.testing.assert_array_equal(laser_inside[masked], r.mask.depth_m[masked])
    np.testing.assert_array_equal(laser_inside[~masked], r.depth_m[~masked])
    assert np.abs(r.depth_m[masked] - r.mask.depth_m[masked]).max() > 0.1


def test_laser_only_is_exact_on_the_flat_synthetic_road(seq):
    r = Pipeline.laser_only(GT).process(seq, 1)
    f = r.frame
    masked = r.mask.depth_m > 0
    np.testing.assert_array_equal(r.depth_m[masked], r.mask.depth_m[masked])
    kinds = seq.synth_meta["surface_kinds"]
    road = np.isin(f.gt_surface_id, [i for i, k in enumerate(kinds) if k == "road"]) & ~masked
    gt = f.gt_depth_m
    rel = np.abs(r.depth_m[road & (gt > 0)] - gt[road & (gt > 0)]) / gt[road & (gt > 0)]
    assert road.sum() > 1000 and np.median(rel) < 0.01         # ground plane from the platform height
    assert r.variant == "laser-only" and r.pl_tilde_velo is None and r.errors_tilde is None


def test_fallbacks_empty_laser_and_no_map(seq, ckpts):
    cfg = PipelineConfig(pose_source="ground-truth", compute_emd=False, laser=LaserConfig(laser_height_m=60.0))
    pipe = Pipeline.from_checkpoints(depth_ckpt=ckpts / "depth_ef2.pt", refine_ckpt=ckpts / "refine_ef2.pt",
                                     config=cfg)
    r = pipe.process(seq, 0)
    assert r.laser.num_hits == 0 and not (r.mask.depth_m > 0).any()
    text = " | ".join(r.notes)
    assert "empty laser scan" in text and "empty 3D-Mask" in text and "tilde PL_t = hat PL_t" in text
    np.testing.assert_array_equal(r.pl_tilde_velo, r.pl_hat_velo)   # identity refinement
    assert "1 scan(s) instead of 5" in text                         # first frame
    r = Pipeline.laser_only(GT).process(seq, 1, local_map=None)
    assert r.errors_hat is None and r.metrics.emd_hat is None and r.metrics.efs_hat is None
    assert not r.long_tail.any() and not r.misaligned.any() and r.metrics.abs_rel is not None


def test_frames_processed_from_two_threads_at_once_match_one_at_a_time(seq, ckpts):
    """process() builds Map_t and hat PL_t's errors on a worker thread shared by every pipeline;
    the viewer runs frames on threads of its own: results must not depend on how they interleave,
    and equal those of every stage run in line (PipelineConfig.overlap=False)."""
    from concurrent.futures import ThreadPoolExecutor

    def make(overlap: bool) -> Pipeline:
        return Pipeline.from_checkpoints(depth_ckpt=ckpts / "depth_ef2.pt", refine_ckpt=ckpts / "refine_ef2.pt",
                                         config=dataclasses.replace(GT, compute_metrics=False, overlap=overlap))

    frames = [3, 0, 2, 1] * 2
    in_line, pipe = make(False), make(True)
    alone = [in_line.process(seq, i) for i in frames]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(lambda i: pipe.process(seq, i), frames))
    for a, b in zip(alone, together):
        assert a.local_map.frame_indices == b.local_map.frame_indices and a.notes == b.notes
        np.testing.assert_array_equal(a.pl_tilde_velo, b.pl_tilde_velo)
        np.testing.assert_array_equal(a.local_map.points_velo, b.local_map.points_velo)
        for e, f in ((a.errors_hat, b.errors_hat), (a.errors_tilde, b.errors_tilde)):
            np.testing.assert_array_equal(e.error_m, f.error_m)
        np.testing.assert_array_equal(a.long_tail, b.long_tail)
    assert list(alone[0].timings_ms) == list(together[0].timings_ms) == [k for k in TIMED_STAGES if k != "metrics"]


def test_odometry_runs_once_per_sequence(seq, monkeypatch):
    import fusionmapping.pipeline as pl

    calls = []
    real = pl.load_or_run_odometry
    monkeypatch.setattr(pl, "load_or_run_odometry", lambda s, c: calls.append(1) or real(s, c))
    pipe = Pipeline.laser_only(PipelineConfig(compute_metrics=False))
    a, b = pipe.process(seq, 3), pipe.process(seq, 2)
    assert len(calls) == 1 and a.local_map.pose_source == "kiss-icp" and len(b.local_map.points_velo) > 0


def test_wrong_checkpoints_are_refused(ckpts, tmp_path):
    with pytest.raises(CheckpointError, match="ef1.*asked for 'ef2'"):
        Pipeline.from_checkpoints(depth_ckpt=ckpts / "depth_ef1.pt", config=PipelineConfig(expected_variant="ef2"))
    with pytest.raises(CheckpointError, match="64x208.*192x640"):
        Pipeline.from_checkpoints(depth_ckpt=ckpts / "depth_ef2.pt", config=PipelineConfig(network_size=(192, 640)))
    with pytest.raises(CheckpointError, match="behind depth variant 'ef1'"):
        Pipeline.from_checkpoints(depth_ckpt=ckpts / "depth_ef2.pt", refine_ckpt=ckpts / "refine_ef1.pt")
    with pytest.raises(CheckpointError, match="fusionmapping.depth.*expected 'fusionmapping.refine'"):
        Pipeline.from_checkpoints(depth_ckpt=ckpts / "depth_ef2.pt", refine_ckpt=ckpts / "depth_ef2.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        Pipeline.from_checkpoints(depth_ckpt=junk)


def test_export_bin_and_ply(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)).astype(np.float32)
    save_bin(tmp_path / "pl.bin", pts)
    back = read_bin(tmp_path / "pl.bin")
    assert back.shape == (500, 4) and (back[:, 3] == 0).all()
    np.testing.assert_array_equal(back[:, :3], pts)
    assert (tmp_path / "pl.bin").stat().st_size == 500 * 16
    colors = rng.uniform(size=(500, 3))
    save_ply(tmp_path / "pl.ply", pts, colors)
    pcd = o3d.io.read_point_cloud(str(tmp_path / "pl.ply"))
    np.testing.assert_allclose(np.asarray(pcd.points), pts, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.colors), np.round(colors * 255) / 255, atol=1e-6)
    save_ply(tmp_path / "plain.ply", pts)
    assert len(o3d.io.read_point_cloud(str(tmp_path / "plain.ply")).points) == 500
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pl.bin", "pl.ply", "plain.ply"]   # no temp files


def test_shipped_default_names_the_missing_file(monkeypatch, tmp_path):
    import fusionmapping.checkpoint_paths as cp

    monkeypatch.setattr(cp, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(CheckpointError, match=r"depth_ef1\.pt.*laser-only"):
        Pipeline.from_checkpoints(config=PipelineConfig(expected_variant="ef1"))


def test_bench_pipeline_rows_run_and_report_where_the_time_goes(seq):
    """The pipeline rows of `fusionmapping bench` (shipped weights, at their size and at 192x640)
    sweep real frames and break the time down by stage."""
    from fusionmapping.evaluation import bench
    from fusionmapping.evaluation.bench_pipeline import bench_stages

    for kw in bench_stages():
        bench.register_stage(**kw)
    ctx = bench.BenchContext(seq, 2, repeats=2)
    rows = {r.name: r for r in bench.run_benchmarks(ctx, ["pipeline_shipped", "pipeline_192x640"], warmup=0)}
    stages = {"load", "laser", "mask", "f_est", "backproject", "refine", "local_map", "band", "map_view", "errors",
              "labels"}
    for r in rows.values():
        assert r.error is None and r.repeats == 2 and r.median_ms > 0
        assert set(r.breakdown_ms) == stages
        assert sum(r.breakdown_ms.values()) <= r.median_ms * 1.5     # medians of parts ~ the total
    assert "| pipeline_shipped |" in bench.format_table(list(rows.values()))


def test_only_data_errors_become_a_no_map_note(monkeypatch):
    """An unreadable sequence costs Map_t (a note); a programming error is raised, not hidden."""
    from types import SimpleNamespace

    import fusionmapping.pipeline as pl
    from fusionmapping.errors import DataError

    seq = SimpleNamespace(root="r", name="s")

    def broken(exc):
        def run(*a, **k):
            raise exc
        return run

    monkeypatch.setattr(pl, "load_or_run_odometry", broken(DataError("r/s", "too few frames")))
    poses, _, note = Pipeline(None, None).poses_world_velo(seq)
    assert poses is None and "too few frames" in note and "no Map_t" in note
    monkeypatch.setattr(pl, "load_or_run_odometry", broken(TypeError("a bug")))
    with pytest.raises(TypeError, match="a bug"):
        Pipeline(None, None).poses_world_velo(seq)
