"""fm-viewer in a real browser: Playwright driving Debian's Chromium (headless, SwiftShader WebGL).

Never runs ``playwright install``: the browser is /usr/bin/chromium. Screenshots are kept in
``test-artifacts/`` (git-ignored) for a person to look at. Skipped with a reason where Chromium
or Playwright is missing.
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from _session_data import SEQ_ID
from viewer_helpers import CHROMIUM, CHROMIUM_ARGS, all_computed, free_port, synthetic_root, tiny_checkpoints

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
    pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)", allow_module_level=True)

from fm_viewer.app import AppConfig, ViewerApp  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.slow]
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
VIEWPORT = {"width": 1280, "height": 720}
SCENE_CLIP = {"x": 0, "y": 0, "width": 840, "height": 720}   # the 3D view left of the control panel


_T0 = time.monotonic()


def _log(msg: str) -> None:
    print(f"[{time.monotonic() - _T0:7.2f}s] {msg}", flush=True)


def _wait(pred, timeout_s: float = 30.0, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return False


def _shot(page, name: str, clip: dict | None = None) -> np.ndarray:
    ARTIFACTS.mkdir(exist_ok=True)
    png = page.screenshot(path=str(ARTIFACTS / f"viewer_{name}.png"), clip=clip)
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)


def _settle(page, seconds: float = 1.0) -> None:
    """Let the client apply the latest messages and render a few frames."""
    page.wait_for_timeout(int(seconds * 1000))


def _differs(a: np.ndarray, b: np.ndarray, min_fraction: float = 0.01) -> bool:
    return float((np.abs(a - b).max(axis=2) > 30).mean()) > min_fraction


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    base = tmp_path_factory.getbasetemp()
    tmp = tmp_path_factory.mktemp("browser_app")
    a = ViewerApp(AppConfig(port=free_port(), variant="ef2", checkpoints=tiny_checkpoints(base),
                            max_points=15_000, bookmarks=tmp / "bookmarks.json", sessions_dir=tmp / "sessions", fps=10.0))
    assert a.open(synthetic_root(), SEQ_ID)
    op = a.opened
    assert _wait(lambda: all_computed(a), 180), a.errors
    assert a.wait_drawn(op.state.key(), 30)
    yield a
    a.stop()


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


HOME_VIEW = {"position": (-14.0, 0.0, 9.0), "look_at": (12.0, 0.0, 0.0)}


def _home(app, page) -> None:
    """Put every browser's camera at the same overview (screenshots then compare frame content)."""
    for client in app.server.get_clients().values():
        client.camera.position = HOME_VIEW["position"]
        client.camera.look_at = HOME_VIEW["look_at"]
    _settle(page, 0.8)


def _open_page(browser, app, connected: threading.Event | None = None):
    before = set(app.server.get_clients())
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    page.goto(app.url)
    # a browser counts as a viser client after its first camera message
    assert _wait(lambda: len(set(app.server.get_clients()) - before) == 1, 60), "the page did not connect"
    client_id = (set(app.server.get_clients()) - before).pop()
    page.get_by_text("Connected").first.wait_for(timeout=30_000)
    _dismiss_toasts(page)
    return ctx, page, client_id


def _dismiss_toasts(page) -> None:
    """Close viser's "Software WebGL rendering detected" notice (it covers part of the view)."""
    try:
        page.locator("#webgl-software-rendering .mantine-Notification-closeButton").click(timeout=5_000)
    except sync_api.Error:
        pass   # no notice (a hardware GPU), nothing to close


@pytest.fixture(scope="module")
def page(browser, app):
    ctx, pg, cid = _open_page(browser, app)
    _home(app, pg)
    yield pg
    ctx.close()


def test_page_loads_connects_and_shows_the_frame(app, page):
    op = app.opened
    key = op.state.key()
    assert app.drawn_key == key
    # server side: the layers of the current frame
    sc = app.scene
    assert sc.camera.visible and sc.lines["mask_lower"].visible
    for name in ("pl_hat", "pl_tilde", "laser", "map"):
        assert sc.clouds[name].visible and len(sc.clouds[name].points) > 0, name
    # page side: the GUI is there and the 3D view is not blank
    assert page.get_by_text("Image + 3D-Mask").first.is_visible()
    assert page.get_by_role("slider").count() >= 4
    img = _shot(page, "loaded")
    view = img[:, : SCENE_CLIP["width"]]
    assert view.std() > 10, "the 3D view looks blank"
    assert (np.abs(view - view[5, 5]).max(axis=2) > 40).mean() > 0.02


def test_moving_the_slider_changes_the_frame(app, page):
    op = app.opened
    app.playback_gui.frame.value = 0
    assert app.wait_drawn(op.state.key(0), 20)
    _home(app, page)
    before = _shot(page, "slider_before", SCENE_CLIP)
    thumb = page.get_by_role("slider").first          # the Frame slider comes first in the panel
    thumb.focus()
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowRight")
    assert _wait(lambda: op.state.playback.frame == 2, 20)
    assert app.wait_drawn(op.state.key(2), 30)
    assert int(app.playback_gui.frame.value) == 2 and thumb.get_attribute("aria-valuenow") == "2"
    _home(app, page)   # arrow keys may also nudge viser's camera: compare at the same view
    after = _shot(page, "slider_after", SCENE_CLIP)
    assert _differs(before, after), "the 3D view did not change with the frame"


def test_toggles_hide_and_show_layers(app, page):
    op = app.opened
    lidar = app.scene.clouds["lidar"]
    assert not op.state.layers["lidar"] and not lidar.visible
    _home(app, page)
    before = _shot(page, "toggle_before", SCENE_CLIP)
    page.get_by_label("LiDAR scan").check()
    assert _wait(lambda: op.state.layers["lidar"] and lidar.visible, 20)
    assert len(lidar.points) > 1000
    _settle(page, 0.8)
    shown = _shot(page, "toggle_lidar_on", SCENE_CLIP)
    assert _differs(before, shown)
    page.get_by_label("LiDAR scan").uncheck()
    assert _wait(lambda: not op.state.layers["lidar"] and not lidar.visible, 20)
    page.get_by_label("Map_t (local map)").uncheck()
    assert _wait(lambda: not app.scene.clouds["map"].visible, 20)
    _settle(page, 0.8)
    hidden = _shot(page, "toggle_map_off", SCENE_CLIP)
    assert _differs(shown, hidden)
    page.get_by_label("Map_t (local map)").check()
    assert _wait(lambda: app.scene.clouds["map"].visible, 20)


def test_a_click_in_the_3d_view_picks_a_point(app, page):
    op = app.opened
    assert app.wait_drawn(op.state.key(), 20)
    cap = op.state.max_points                          # tilde PL_t is drawn across the tilde and
    pts = app.scene.drawn_model.tilde.points_velo[:cap]   # highlight layers: pick from all of it
    target = pts[int(np.argmax(pts[:, 2]))].astype(float)   # the highest point: nothing in front of it
    client = next(iter(app.server.get_clients().values()))
    cam = target + np.array([-12.0, 2.0, 8.0])
    client.camera.position = tuple(cam)
    client.camera.look_at = tuple(target)
    _settle(page, 0.8)
    _log("camera set")
    op.state.pick = None
    page.mouse.click(VIEWPORT["width"] / 2, VIEWPORT["height"] / 2)   # the canvas centre: the look-at ray
    assert _wait(lambda: op.state.pick is not None, 20), "the click did not reach the server"
    _log("picked")
    pick = op.state.pick
    assert pick.layer == "pl_tilde" and pick.frame == op.state.playback.frame
    # the picked point is on the click ray (the view's centre ray, through the target) and is
    # the front-most point there: what the user sees under the cursor
    p = np.asarray(pick.point_velo) - cam
    ray = (target - cam) / np.linalg.norm(target - cam)
    assert np.arccos(np.clip(p @ ray / np.linalg.norm(p), -1, 1)) < 0.015
    assert p @ ray <= np.linalg.norm(target - cam) * 1.01 + 1e-6
    assert any(np.allclose(pick.point_velo, q, atol=1e-4) for q in pts)
    # back to the overview (close-ups of big points are slow to fill in software WebGL)
    client.camera.position = HOME_VIEW["position"]
    client.camera.look_at = HOME_VIEW["look_at"]
    page.get_by_role("tab", name="Inspect").click()
    page.get_by_text(f"({pick.pixel_uv[0]}, {pick.pixel_uv[1]})").first.wait_for(timeout=30_000)
    _log("inspect shown")
    _settle(page)
    _shot(page, "picked")
    _log("shot")


def test_two_browsers_and_one_closing_mid_playback(app, browser, page):
    op = app.opened
    page.get_by_role("button", name="Play").click()   # playback started from the page
    assert _wait(lambda: op.state.playback.playing, 10)
    _log("playing")
    ctx2, page2, cid2 = _open_page(browser, app)       # a second browser joins mid-playback
    _log("opened 2nd")
    assert len(app.server.get_clients()) == 2
    start_draws = app.draw_count
    assert _wait(lambda: app.draw_count >= start_draws + 3, 20), "playback did not advance"
    _log("advanced")
    ctx2.close()                                       # and goes away mid-playback
    _log("closed")
    assert _wait(lambda: cid2 not in app.server.get_clients(), 20)
    assert len(app.server.get_clients()) == 1
    # the server keeps playing, and the remaining page keeps receiving and applying frames
    draws = app.draw_count
    assert _wait(lambda: app.draw_count >= draws + 5, 20), "playback stopped when a browser closed"
    assert op.state.playback.playing and not app.errors
    fps = op.state.playback.achieved_fps()
    assert fps is not None and fps > 2.0
    _log("played on")
    app.toggle_play(False)
    assert not op.state.playback.playing
    frame = op.state.playback.frame
    assert app.wait_drawn(op.state.key(), 20)
    # the page shows the frame the server paused on (its slider caught up with the broadcast)
    page.get_by_role("slider").first.wait_for()
    assert _wait(lambda: page.get_by_role("slider").first.get_attribute("aria-valuenow") == str(frame), 60)
    assert page.get_by_text("Connected").first.is_visible()
    _log("slider caught up")
    _shot(page, "after_close")
    _log("done")


def _panel_image(page, label: str):
    """The <img> of the GUI image labelled ``label`` (viser puts the label just above it)."""
    return page.get_by_text(label).first.locator("xpath=..").locator("img").first


def _element_shot(page, locator, name: str) -> np.ndarray:
    ARTIFACTS.mkdir(exist_ok=True)
    locator.scroll_into_view_if_needed()
    page.mouse.move(5, 5)                 # off the image: a hovered image shows viser's zoom button
    page.wait_for_timeout(300)
    png = locator.screenshot(path=str(ARTIFACTS / f"viewer_{name}.png"))
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)


def test_a_what_if_slider_moves_the_mask(app, page):
    """The What-if tab's 3D-Mask upper extent, moved with the keyboard in the page: the frame is
    recomputed under the new setting and the page's mask panel changes, with the previous setting's
    panel shown beside it (the A/B)."""
    op = app.opened
    st = op.state
    assert app.wait_drawn(st.key(), 30)
    old_key = st.key()
    old = op.worker.cache.peek(old_key)
    upper_before = np.array(app.scene.lines["mask_upper"].points)
    panel = _panel_image(page, "Image + 3D-Mask (L_l blue")
    panel_before = _element_shot(page, panel, "whatif_panel_before")
    page.get_by_role("tab", name="What-if").click()
    thumb = (page.get_by_text("3D-Mask above L_u (m)").first.locator("xpath=ancestor::*[.//*[@role='slider']][1]")
             .locator("[role=slider]").first)
    assert thumb.get_attribute("aria-valuenow") == "0.8"
    thumb.focus()
    for _ in range(8):                                   # 0.8 -> 1.2 m in steps of 0.05
        page.keyboard.press("ArrowRight")
    assert _wait(lambda: st.sensor.mask_above_m == pytest.approx(1.2), 30), st.sensor
    new_key = st.key()
    assert new_key.sensor != old_key.sensor and st.sensor_prev is not None
    assert app.wait_drawn(new_key, 120), app.errors
    _log("recomputed under the new setting")
    new = op.worker.cache.peek(new_key)
    assert new.key == new_key and new.scene.mask_coverage > old.scene.mask_coverage
    upper_after = np.array(app.scene.lines["mask_upper"].points)
    assert upper_after[..., 2].max() == pytest.approx(upper_before[..., 2].max() + 0.4, abs=1e-3)
    # the page: the 2D mask panel changed, and the A/B shows the previous setting's beside the new
    _settle(page, 1.0)
    panel_after = _element_shot(page, panel, "whatif_panel_after")
    assert _differs(panel_before, panel_after, 0.01), "the mask panel did not change in the page"
    new_img = _element_shot(page, _panel_image(page, "New: image + 3D-Mask"), "whatif_ab_new")
    assert _wait(lambda: st.sensor_prev is not None and op.worker.ready(st.key(sensor=st.sensor_prev)), 60)
    _settle(page, 1.0)
    prev_img = _element_shot(page, _panel_image(page, "Previous: image + 3D-Mask"), "whatif_ab_previous")
    h, w = min(new_img.shape[0], prev_img.shape[0]), min(new_img.shape[1], prev_img.shape[1])   # layout rounding
    assert _differs(new_img[:h, :w], prev_img[:h, :w], 0.01), "the A/B shows the same mask twice"
    assert page.get_by_text("| previous | new |").count() == 0       # rendered as a table, not as text
    assert page.get_by_text("3D-Mask pixels (%)").first.is_visible()
