"""Long-tail / misalignment detector: unit checks and precision/recall on corrupted synthetic depth.

The proof on synthetic frames (``test_detector_precision_recall_on_corrupted_ground_truth``):
take a frame's dense ground-truth depth, corrupt it in two controlled ways and run the detector
against Map_t (LiDAR scans merged with ground-truth poses):

* **smear** (the long tail of a convolutional prediction): within ``SMEAR_PX`` pixels of every
  depth discontinuity (neighbouring depths differ by more than 15 %), the depth is replaced by
  the mean of the valid depths in a (2 SMEAR_PX + 1)^2 box: foreground and background blended
  across the edge, as a network's blur does;
* **shift** (misalignment): the three building / car / fence surfaces with the largest interiors
  are pushed back along their rays by ``SHIFT_REL`` (12 %) of their depth. The offset is 0 within
  ``MARGIN_PX`` of the surface's outline and fades in over the next ``TAPER_PX`` pixels, so the
  shift adds no new depth step at its border (a step would be a discontinuity, whose smear is a
  long tail by definition) and the shifted points lie farther from existing edges than the
  detector's window reaches (next to an edge, an error in a window-based detector's reach is
  ambiguous by construction: both labels would be defensible).

Truth: among the points the detector calls erroneous (distance to Map_t above threshold), those
from smeared pixels are long tails, those from shifted, unsmeared pixels are misaligned; points
whose uncorrupted position Map_t does not cover (the LiDAR's vertical field of view ends at +2
degrees) are left out. Precision and recall of both labels must exceed 0.9.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from fusionmapping.evaluation.diagnostics import (
    DiagnosticsConfig,
    band_score,
    diagnose,
    discontinuity_band,
    erroneous,
    label_points,
    plane_residual,
    point_errors,
)
from fusionmapping.pipeline import backproject_depth

SMEAR_PX = 3
SHIFT_REL = 0.12
TAPER_PX = 20
MARGIN_PX = 8


def _plane_depth(K: np.ndarray, n: np.ndarray, d: float, H: int, W: int) -> np.ndarray:
    """z-depth of the plane n.p = d (camera frame) seen through K."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    with np.errstate(divide="ignore"):
        t = d / (rays @ n)
    return np.where(t > 0, t, 0.0)


K = np.array([[300.0, 0, 160], [0, 300, 48], [0, 0, 1]])


def test_plane_residual_zero_on_planes_large_at_steps():
    ground = _plane_depth(K, np.array([0.0, 1.0, 0.0]), 1.65, 96, 320)       # road seen from 1.65 m
    ground[:49] = 0.0                                                      # above the horizon: sky
    wall = _plane_depth(K, np.array([0.6, 0.0, 0.8]), 12.0, 96, 320)        # slanted facade
    for depth in (wall, ground):
        res = plane_residual(depth, 9)
        valid = ndimage.binary_erosion(depth > 0, iterations=5)
        assert np.abs(res[valid]).max() < 1e-3
    step = wall.copy()
    step[:, 160:] *= 1.5                                                     # an occluding edge
    band = discontinuity_band(step, DiagnosticsConfig(reference_width_px=320))
    assert band[:, 154:166].all() and not band[:, :148].any() and not band[:, 172:].any()
    # one score image gives the band of any threshold
    rng = np.random.default_rng(0)
    noisy = step * (1 + 0.01 * rng.standard_normal(step.shape))
    for t in (0.01, 0.02, 0.05):
        cfg = DiagnosticsConfig(reference_width_px=320, band_rel_residual=t)
        np.testing.assert_array_equal(band_score(noisy, cfg) > t, discontinuity_band(noisy, cfg))


def test_config_scales_with_resolution():
    cfg = DiagnosticsConfig()
    assert cfg.scaled(640) == ([9, 13], 2)
    wins, dil = cfg.scaled(1242)
    assert wins == [17, 25] and dil == 4 and all(w % 2 == 1 for w in wins)


def test_point_errors_and_labels():
    m = np.array([[10.0, 0, 0], [10.0, 5.0, 0], [20.0, 0, 0]])
    pts = np.array([[10.0, 0.3, 0.4], [10.0, 5.0, -2.0], [35.0, 0, 0]], np.float32)
    e = point_errors(pts, m)
    np.testing.assert_allclose(e.error_m, [0.5, 2.0, 15.0], atol=1e-6)
    np.testing.assert_allclose(e.bev_m, [0.3, 0.0, 15.0], atol=1e-6)
    np.testing.assert_allclose(e.height_m, [0.4, -2.0, 0.0], atol=1e-6)
    cfg = DiagnosticsConfig(error_abs_m=0.5, error_rel=0.03)
    # thresholds: max(0.5, 0.03 * range) = 0.5, 0.5, 1.05
    np.testing.assert_array_equal(erroneous(e, pts, cfg), [False, True, True])
    band = np.zeros((4, 4), bool)
    band[1, 2] = True
    lt, ma = label_points(e, pts, np.array([[2, 1], [2, 1], [0, 0]]), band, cfg)
    np.testing.assert_array_equal(lt, [False, True, False])
    np.testing.assert_array_equal(ma, [False, False, True])
    # beyond max_range_m (the pipeline passes Map_t's crop radius) there is no reference: NaN, never labelled
    near = point_errors(pts, m, max_range_m=20.0)
    np.testing.assert_allclose(near.error_m[:2], [0.5, 2.0], atol=1e-6)
    assert np.isnan(near.error_m[2]) and np.isnan(near.bev_m[2]) and np.isnan(near.height_m[2])
    np.testing.assert_array_equal(erroneous(near, pts, cfg), [False, True, False])
    none = point_errors(pts, None)
    assert np.isnan(none.error_m).all()
    lt, ma = label_points(none, pts, np.zeros((3, 2), int), band, cfg)
    assert not lt.any() and not ma.any()


# --- the proof on synthetic frames ----------------------------------------------------------


@pytest.fixture(scope="module")
def synth_seq(synth_sequence):
    from fusionmapping.data import open_sequence

    return open_sequence(*synth_sequence("urban", 3, seed=7, width=640, height=192, lidar_columns=1024))


def _smear(depth: np.ndarray, w: int, jump: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    valid = depth > 0
    logd = np.log(np.where(valid, depth, 1.0))
    disc = np.zeros_like(valid)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        j = (np.abs(logd[tuple(a)] - logd[tuple(b)]) > np.log1p(jump)) & valid[tuple(a)] & valid[tuple(b)]
        disc[tuple(a)] |= j
        disc[tuple(b)] |= j
    zone = ndimage.binary_dilation(disc, iterations=w) & valid
    num = ndimage.uniform_filter(np.where(valid, depth, 0.0), size=2 * w + 1)
    den = ndimage.uniform_filter(valid.astype(np.float64), size=2 * w + 1)
    return np.where(zone, num / np.maximum(den, 1e-9), depth), zone


def _shift(depth: np.ndarray, surface: np.ndarray, kinds: list[str]) -> tuple[np.ndarray, np.ndarray]:
    valid = (depth > 0) & (depth < 80)
    # the three building / car / fence surfaces with the largest interior (pixels farther than
    # TAPER_PX from the surface's outline, where the full shift applies)
    cands = [i for i in np.unique(surface[valid]) if kinds[i] in ("building", "car", "fence")]
    dist = {i: ndimage.distance_transform_edt(surface == i) for i in cands}
    chosen = sorted(cands, key=lambda i: -int((dist[i] >= MARGIN_PX + TAPER_PX).sum()))[:3]
    assert len(chosen) == 3
    out = depth.copy()
    for sid in chosen:
        out = out * (1.0 + SHIFT_REL * np.clip((dist[sid] - MARGIN_PX) / TAPER_PX, 0.0, 1.0))
    return out, out != depth


def _precision_recall(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    tp = float((pred & truth).sum())
    return tp / max(int(pred.sum()), 1), tp / max(int(truth.sum()), 1)


def _scores(seq, cfg: DiagnosticsConfig) -> tuple[float, float, float, float, int, int]:
    """(precision LT, recall LT, precision MA, recall MA, #LT truth, #MA truth) over frames 1 and 2."""
    from fusionmapping.data.localmap import LocalMapConfig, build_local_map

    kinds = seq.synth_meta["surface_kinds"]
    pred_lt, pred_ma, true_lt, true_ma = [], [], [], []
    for k in (1, 2):
        f = seq[k]
        lm = build_local_map(seq, k, seq.poses_world_velo, LocalMapConfig(num_scans=3))
        gt = f.gt_depth_m.astype(np.float64)
        shifted, shift_px = _shift(gt, f.gt_surface_id, kinds)
        corrupted, smear_px = _smear(shifted, SMEAR_PX)
        both = (gt > 0.5) & (gt <= 80) & (corrupted > 0.5) & (corrupted <= 80)
        # both clouds from the same pixels
        pts_true, uv = backproject_depth(np.where(both, gt, 0).astype(np.float32), f.calib)
        pts_bad, uv_bad = backproject_depth(np.where(both, corrupted, 0).astype(np.float32), f.calib)
        np.testing.assert_array_equal(uv, uv_bad)
        covered = point_errors(pts_true, lm.points_velo).error_m < 0.25
        clean = diagnose(pts_true, uv, gt, lm.points_velo, cfg)
        assert not (clean.erroneous & covered).any()     # uncorrupted depth: nothing is labelled
        diag = diagnose(pts_bad, uv, corrupted, lm.points_velo, cfg)
        in_smear = smear_px[uv[:, 1], uv[:, 0]]
        in_shift = shift_px[uv[:, 1], uv[:, 0]]
        bad = diag.erroneous & covered
        assert not (bad & ~in_smear & ~in_shift).any()   # every error comes from a corruption
        pred_lt.append(diag.long_tail[covered])
        pred_ma.append(diag.misaligned[covered])
        true_lt.append((bad & in_smear)[covered])
        true_ma.append((bad & in_shift & ~in_smear)[covered])
    p_lt, r_lt = _precision_recall(np.concatenate(pred_lt), np.concatenate(true_lt))
    p_ma, r_ma = _precision_recall(np.concatenate(pred_ma), np.concatenate(true_ma))
    return p_lt, r_lt, p_ma, r_ma, int(np.concatenate(true_lt).sum()), int(np.concatenate(true_ma).sum())


@pytest.mark.slow
def test_detector_precision_recall_on_corrupted_ground_truth(synth_seq):
    p_lt, r_lt, p_ma, r_ma, n_lt, n_ma = _scores(synth_seq, DiagnosticsConfig())
    print(f"long tail: precision {p_lt:.3f} recall {r_lt:.3f} ({n_lt} points); "
          f"misaligned: precision {p_ma:.3f} recall {r_ma:.3f} ({n_ma} points)")
    assert min(p_lt, r_lt, p_ma, r_ma) > 0.9
    assert n_lt > 1000 and n_ma > 1000


@pytest.mark.slow
@pytest.mark.parametrize("bad", [dict(windows_px=(3,), band_dilate_px=0),     # band too thin: smears missed
                                 dict(windows_px=(25,), band_dilate_px=6)])   # too wide: swallows surfaces
def test_the_protocol_rejects_a_mistuned_band(synth_seq, bad):
    """The same protocol fails a detector whose band is too thin or too wide."""
    assert min(_scores(synth_seq, DiagnosticsConfig(**bad))[:4]) < 0.9
