"""fm-viewer on a ROS 2 bag with a camera and a planar laser only, in real headless Chromium.

A synthetic indoor sequence with its native planar scan is written as a ROS 2 bag (sqlite3) with
a LaserScan topic and no 3D LiDAR (:mod:`fusionmapping.data.bag_write`), opened the way
``fm-viewer --bag FILE`` opens it, and the page shows the image, the 3D-Mask and the pseudo-LiDAR;
Map_t, which needs a 3D LiDAR, is left out with one line saying so.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from viewer_helpers import CHROMIUM, CHROMIUM_ARGS, free_port, tiny_checkpoints, wait_until

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
    pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)", allow_module_level=True)

import fusionmapping as fm  # noqa: E402
from fm_viewer.app import AppConfig, ViewerApp  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.slow]
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"



@pytest.fixture(scope="module")
def bag_path(tmp_path_factory):
    from fusionmapping.data.bag_write import sequence_content, write_bag
    from fusionmapping.data.synth import SynthConfig, generate

    tmp = tmp_path_factory.mktemp("viewer_bag")
    root = generate(SynthConfig(scene="indoor", num_frames=4, seed=1, image_width=320, image_height=96), tmp / "synth")
    seq = fm.open_sequence(root, fm.available_sequences(root)[0])
    content = sequence_content(seq, range(4), lidar=False, scan=True, ground_z_m=-float(seq.synth_meta["lidar_height_m"]),
                               T_base_velo=np.eye(4))
    return write_bag(tmp / "robot_run", content, "ros2-sqlite3")


@pytest.fixture(scope="module")
def app(bag_path, tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FM_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        yield from _app(bag_path, tmp_path_factory)


def _app(bag_path, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bag_app")
    a = ViewerApp(AppConfig(port=free_port(), variant="ef2", checkpoints=tiny_checkpoints(tmp_path_factory.getbasetemp()),
                            max_points=15_000, bookmarks=tmp / "bookmarks.json", sessions_dir=tmp / "sessions"))
    from fm_viewer.cli import ServeConfig, resolve_sequence

    cfg = ServeConfig(bag=bag_path)                      # what `fm-viewer --bag FILE` resolves and opens
    root, seq_id = resolve_sequence(cfg)
    assert fm.is_bag_path(root)
    assert a.open(root, seq_id, sequence=fm.open_sequence(root, seq_id, bag=cfg.bag_options())), a.errors
    op = a.opened
    assert wait_until(lambda: op.source.poses_ready, 60)
    assert a.wait_drawn(op.state.key(), 120), a.errors
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(app):
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        ctx = b.new_context(viewport={"width": 1280, "height": 720})
        pg = ctx.new_page()
        before = set(app.server.get_clients())
        pg.goto(app.url)
        assert wait_until(lambda: len(set(app.server.get_clients()) - before) == 1, 60), "the page did not connect"
        pg.get_by_text("Connected").first.wait_for(timeout=30_000)
        yield pg
        b.close()


def test_bag_without_lidar_shows_image_mask_and_pseudo_lidar(app, page):
    op = app.opened
    assert not op.source.seq.has_lidar and op.source.seq.has_laser
    sc = app.scene
    assert sc.camera.visible and sc.lines["mask_lower"].visible and len(sc.lines["mask_lower"].points) > 0
    for name in ("pl_hat", "laser"):
        assert sc.clouds[name].visible and len(sc.clouds[name].points) > 100, name
    assert len(sc.clouds["map"].points) == 0 or not sc.clouds["map"].visible
    note = op.source.pose_note or ""
    assert "no 3D LiDAR" in note and "\n" not in note, note          # Map_t: one line saying why not
    # the page: the image panel with the mask drawn in, and a 3D view that is not blank
    panel = page.get_by_text("Image + 3D-Mask").first
    assert panel.is_visible()
    page.wait_for_timeout(1500)
    ARTIFACTS.mkdir(exist_ok=True)
    png = page.screenshot(path=str(ARTIFACTS / "viewer_bag_no_lidar.png"))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)
    view = img[:, :840]
    assert view.std() > 10 and (np.abs(view - view[5, 5]).max(axis=2) > 40).mean() > 0.02, "the 3D view looks blank"
    shown = page.locator("img").evaluate_all("els => els.filter(e => e.naturalWidth > 100).length")
    assert shown >= 1, "no image in the panel"
    assert page.get_by_text("no 3D LiDAR").count() >= 1, "the page does not say why Map_t is missing"
