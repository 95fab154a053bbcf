"""Paper-style figures: each kind renders headless on a small synthetic sequence, shows the layers
it is about in the palette's colours, and differs between variants.

Variants here (no depth network is trained in a test): A = laser-only with the laser sliced out
of the Velodyne scan; B = laser-only with the synthetic planar scanner's own scan, plus an F_refine
trained for 15 steps with the refinement loss. A and B have different hat PL_t (different laser
scans give different 3D-Masks and depth) and B has a tilde PL_t that differs from its hat PL_t.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from _session_data import laser_only_pipeline, small_sequence, trained_refine_checkpoint

A, B = "laser-only/extracted", "laser-only/native+refine"
FRAMES = (2, 4)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from fusionmapping.data import open_sequence

    root, seq_id = small_sequence()
    seq = open_sequence(root, seq_id)
    ckpt_dir = tmp_path_factory.mktemp("ckpt")
    ckpt = trained_refine_checkpoint(ckpt_dir / "refine_laser-only.pt", seq)
    # stride 2, as `fusionmapping figures` draws (denser than the pipeline's default 4)
    pipes = {A: laser_only_pipeline(laser_source="extracted", stride=2),
             B: laser_only_pipeline(laser_source="native", refine_ckpt=ckpt, stride=2)}
    results = {(f, v): pipes[v].process(seq, f) for v in (A, B) for f in FRAMES}
    return {"root": root, "seq_id": seq_id, "ckpt_dir": ckpt_dir, "results": results}


def _render(fig):
    """(RGB array, {axes index: (row0, row1, col0, col1)} of each axes' data area)."""
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(np.int64)
    H = img.shape[0]
    boxes = {}
    for i, ax in enumerate(fig.axes):
        bb = ax.get_window_extent()
        boxes[i] = (int(H - bb.y1) + 2, int(H - bb.y0) - 2, int(bb.x0) + 2, int(bb.x1) - 2)
    return img, boxes


def _crop(img, box):
    r0, r1, c0, c1 = box
    return img[r0:r1, c0:c1]


def _count_colour(img, hexv: str, tol: int = 40) -> int:
    rgb = np.array([int(hexv[i:i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(img - rgb).max(axis=-1) <= tol).sum())


def _not_blank(img):
    colours = len(np.unique(img.reshape(-1, 3) @ np.array([1 << 16, 1 << 8, 1])))
    assert img.std() > 10 and colours > 200, f"blank-looking figure: std {img.std():.1f}, {colours} colours"


def _close(fig):
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_the_variants_really_differ(setup):
    r = setup["results"]
    a, b = r[(2, A)], r[(2, B)]
    assert len(a.pl_hat_velo) > 1000 and len(b.pl_hat_velo) > 1000
    assert a.laser.num_hits != b.laser.num_hits or not np.allclose(a.laser.ranges_m, b.laser.ranges_m)
    assert not np.array_equal(a.depth_m, b.depth_m)
    assert a.pl_tilde_velo is None and b.pl_tilde_velo is not None
    assert np.abs(b.pl_tilde_velo - b.pl_hat_velo).max() > 0.05
    assert a.long_tail.any() and a.local_map is not None


@pytest.fixture(scope="module")
def style():
    from fusionmapping.evaluation import figures as F

    return F.Style(max_points=8000, dpi=80, lateral_m=18.0)


@pytest.mark.slow
def test_gt_vs_prediction_figure_shows_both_clouds_and_differs_between_variants(setup, style):
    """4: GT red vs prediction blue, bird's-eye + side; A and B differ inside the plot areas."""
    from fusionmapping.evaluation import figures as F

    r = setup["results"]
    P = F.PALETTE
    crops = {}
    for v in (A, B):
        fig = F.figure_gt_vs_prediction(r[(2, v)], style=style)
        img, boxes = _render(fig)
        _close(fig)
        _not_blank(img)
        for i in (0, 1):
            assert _count_colour(_crop(img, boxes[i]), P["gt"]) > 100, "no red ground truth"
            assert _count_colour(_crop(img, boxes[i]), P["pl_hat"]) > 200, "no blue prediction"
        crops[v] = [_crop(img, boxes[i]) for i in (0, 1)]
    for i in (0, 1):
        assert crops[A][i].shape == crops[B][i].shape
        assert np.abs(crops[A][i] - crops[B][i]).mean() > 0.5, "the two variants look the same"


@pytest.mark.slow
def test_problem_figure_shows_lidar_monocular_and_fused_with_highlights(setup, style):
    """1: problem figure: LiDAR | monocular | fused, with long-tail and misaligned highlights."""
    from fusionmapping.evaluation import figures as F

    r = setup["results"]
    P = F.PALETTE
    fig = F.figure_problem(r[(2, A)], r[(2, B)], style=style)
    img, boxes = _render(fig)
    _close(fig)
    _not_blank(img)
    assert _count_colour(_crop(img, boxes[0]), P["gt"]) > 200
    assert _count_colour(_crop(img, boxes[0]), P["pl_hat"]) < 20  # panel (a) is LiDAR only
    assert _count_colour(_crop(img, boxes[1]), P["long_tail"], tol=30) > 20
    assert _count_colour(_crop(img, boxes[1]), P["misaligned"], tol=30) > 20
    assert _count_colour(_crop(img, boxes[2]), P["pl_tilde"], tol=30) > 200  # fused = refined cloud


@pytest.mark.slow
def test_mask_figure_shows_the_laser_and_both_boundaries(setup, style):
    """2: 3D-Mask figure: laser from above, boundaries (green lower, purple upper), masked area."""
    from fusionmapping.evaluation import figures as F

    r = setup["results"]
    P = F.PALETTE
    mask_crops = {}
    for v in (A, B):
        fig = F.figure_mask(r[(2, v)], style=style)
        img, boxes = _render(fig)
        _close(fig)
        _not_blank(img)
        assert _count_colour(_crop(img, boxes[0]), P["laser"], tol=30) > 50
        assert _count_colour(_crop(img, boxes[1]), P["mask_lower"], tol=30) > 20
        assert _count_colour(_crop(img, boxes[1]), P["mask_upper"], tol=30) > 20
        mask_crops[v] = _crop(img, boxes[2])
    assert np.abs(mask_crops[A] - mask_crops[B]).mean() > 0.2, "different laser scans, same mask figure"


@pytest.mark.slow
def test_refinement_figure_needs_f_refine_and_shows_before_and_after(setup, style):
    """3: refinement before/after with long-tail clusters circled (variant with F_refine only)."""
    from fusionmapping.evaluation import figures as F

    r = setup["results"]
    P = F.PALETTE
    with pytest.raises(Exception, match="needs a variant with F_refine"):
        F.figure_refinement(r[(2, A)], style=style)
    fig = F.figure_refinement(r[(2, B)], style=style)
    img, boxes = _render(fig)
    _close(fig)
    _not_blank(img)
    before, after = _crop(img, boxes[0]), _crop(img, boxes[1])
    assert _count_colour(before, P["pl_hat"]) > 200 and _count_colour(after, P["pl_tilde"], tol=30) > 200
    assert _count_colour(after, P["pl_hat"], tol=10) < _count_colour(before, P["pl_hat"], tol=10) / 5
    assert np.abs(_crop(img, boxes[2]) - _crop(img, boxes[3])).mean() > 0.5  # side views differ
    assert F.point_clusters(np.stack(F._bev_coords(r[(2, B)].pl_hat_velo[r[(2, B)].long_tail]), 1))


@pytest.mark.slow
def test_grid_figure_has_one_row_per_frame_and_differing_variant_panels(setup, style):
    """5: grid: rows = frames, columns = image + one panel per variant; variant panels differ."""
    from fusionmapping.evaluation import figures as F

    r = setup["results"]
    P = F.PALETTE
    fig = F.figure_grid(r, FRAMES, (A, B), style=style)
    img, boxes = _render(fig)
    _close(fig)
    _not_blank(img)
    assert len(boxes) == len(FRAMES) * 3
    for row in range(len(FRAMES)):
        pa, pb = _crop(img, boxes[row * 3 + 1]), _crop(img, boxes[row * 3 + 2])
        assert pa.shape == pb.shape and np.abs(pa - pb).mean() > 0.5
        assert _count_colour(_crop(img, boxes[row * 3]), P["mask_lower"], tol=30) > 20


@pytest.mark.slow
def test_figures_cli_writes_png_and_pdf_with_descriptive_names(setup, tmp_path):
    from PIL import Image

    from fusionmapping.evaluation.figures_cli import main

    out = tmp_path / "figs"
    rc = main(["--data-root", str(setup["root"]), "--sequence", setup["seq_id"], "--frames", "2",
               "--out", str(out), "--variants", "laser-only", "laser-only+refine",
               "--checkpoints-dir", str(setup["ckpt_dir"]), "--figures", "problem", "refinement", "gt-vs-pred", "grid",
               "--pose-source", "ground-truth", "--no-compute-emd", "--max-points", "6000", "--dpi", "70"],
              prog="fusionmapping figures")
    assert rc == 0
    manifest = json.loads((out / "figures.json").read_text())
    names = sorted(n for e in manifest["figures"] for n in e["files"])
    assert names == sorted([
        "fig1_problem_lidar-vs-monocular-vs-fused_sess_f000002.png",
        "fig1_problem_lidar-vs-monocular-vs-fused_sess_f000002.pdf",
        "fig3_refinement_before-after_long-tails-circled_sess_f000002_laser-only-refine.png",
        "fig3_refinement_before-after_long-tails-circled_sess_f000002_laser-only-refine.pdf",
        # one fig4 only: laser-only+refine has the same hat PL_t as laser-only
        "fig4_gt-red-vs-prediction-blue_bev-and-side_sess_f000002_laser-only.png",
        "fig4_gt-red-vs-prediction-blue_bev-and-side_sess_f000002_laser-only.pdf",
        "fig5_qualitative-grid_1frames-x-2variants_sess.png",
        "fig5_qualitative-grid_1frames-x-2variants_sess.pdf",
    ])
    for name in names:
        data = (out / name).read_bytes()
        if name.endswith(".pdf"):
            assert data.startswith(b"%PDF-") and len(data) > 10_000
        else:
            img = np.asarray(Image.open(out / name).convert("RGB")).astype(np.int64)
            _not_blank(img)
    assert set(manifest["metrics"]) == {"2/laser-only", "2/laser-only+refine"}
    assert manifest["palette"]["gt"] == "#d62728"


def test_frame_and_variant_specs_are_checked():
    from fusionmapping.data.selection import parse_frames
    from fusionmapping.errors import ConfigError
    from fusionmapping.evaluation.figures_cli import parse_variant

    assert parse_frames("12,40", 60) == [12, 40]
    assert parse_frames("3,10:12,-1", 60) == [3, 10, 11, 59]
    assert parse_variant("ef2+refine") == ("ef2", True) and parse_variant("none") == ("none", False)
    with pytest.raises(ConfigError, match="out of range"):
        parse_frames("12,60", 60)
    with pytest.raises(ConfigError, match="is not a frame selection"):
        parse_frames("twelve", 60)
    with pytest.raises(ConfigError, match="unknown variant"):
        parse_variant("ef4")
    with pytest.raises(ConfigError, match="only suffix"):
        parse_variant("ef2+fast")


def test_importing_figures_loads_no_plotting_or_viewer_stack():
    import subprocess
    import sys

    code = ("import sys, fusionmapping.evaluation.figures; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'matplotlib', 'rerun', 'viser', 'torch'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
