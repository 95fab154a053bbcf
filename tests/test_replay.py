"""Session replay: `fm-viewer replay` serves rerun's web viewer for a recording on 127.0.0.1,
and the page loads and shows the recording in headless Chromium (Debian's, via Playwright)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from _session_data import laser_only_pipeline, small_sequence

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = Path(os.environ.get("FM_TEST_ARTIFACTS", ROOT / "test-artifacts"))
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run"]


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    """A 2-frame laser-only session recorded with record_session, as `sessions/<name>` + latest
    (logged sparsely: the browser test's cost is the software rasteriser drawing it)."""
    from fm_viewer.rr_log import LogOptions
    from fm_viewer.session import new_session_dir, record_session
    from fusionmapping.data import open_sequence

    root, seq_id = small_sequence()
    seq = open_sequence(root, seq_id)
    pipe = laser_only_pipeline()
    sessions = tmp_path_factory.mktemp("sessions")
    out = new_session_dir(sessions, "replay")
    record_session((pipe.process(seq, i) for i in (1, 2)), out,
                   options=LogOptions(pl_max_points=8000, map_max_points=8000, lidar_max_points=0))
    return out


def _listening(port: int) -> list[str]:
    """Local addresses listening on TCP ``port`` (from /proc/net/tcp and tcp6)."""
    addrs = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            ip_hex, port_hex = local.split(":")
            if int(port_hex, 16) == port and state == "0A":  # LISTEN
                if len(ip_hex) == 8:
                    addrs.append(".".join(str(int(ip_hex[i:i + 2], 16)) for i in (6, 4, 2, 0)))
                else:
                    addrs.append("::" if set(ip_hex) == {"0"} else ip_hex)
    return addrs


def test_resolve_rrd_names_what_is_wrong(tmp_path, session_dir):
    from fm_viewer.replay import resolve_rrd
    from fusionmapping.errors import DataError

    assert resolve_rrd(session_dir) == (session_dir / "session.rrd").resolve()
    assert resolve_rrd(session_dir / "session.rrd") == (session_dir / "session.rrd").resolve()
    assert resolve_rrd(session_dir.parent / "latest") == (session_dir / "session.rrd").resolve()
    with pytest.raises(DataError, match="no such session folder"):
        resolve_rrd(tmp_path / "nope")
    with pytest.raises(DataError, match="record one with"):
        resolve_rrd(tmp_path / "latest")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="has no session.rrd"):
        resolve_rrd(tmp_path / "empty")
    (tmp_path / "run.json").write_text("{}")
    with pytest.raises(DataError, match="not a rerun recording"):
        resolve_rrd(tmp_path / "run.json")
    os.symlink("gone", tmp_path / "dangling")
    with pytest.raises(DataError, match="dangling"):
        resolve_rrd(tmp_path / "dangling")
    from fm_viewer.replay import ReplayServer, has_footer

    (tmp_path / "bad.rrd").write_bytes(b"not a recording" * 20)
    with pytest.raises(DataError, match="not a readable rerun recording"):
        ReplayServer(tmp_path / "bad.rrd", web_port=19700, grpc_port=19800)
    assert has_footer(session_dir / "session.rrd")


def test_replay_cli_serves_on_localhost_and_prints_the_url(session_dir):
    from fm_viewer.replay import free_port

    web = free_port("127.0.0.1", 19300)
    grpc = free_port("127.0.0.1", 19400)
    proc = subprocess.Popen([sys.executable, "-m", "fm_viewer.cli", "replay", str(session_dir.parent / "latest"),
                             "--web-port", str(web), "--grpc-port", str(grpc)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, RERUN_TELEMETRY_ENABLED="false"))
    try:
        url = proc.stdout.readline().strip()
        assert url == (f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"), \
            proc.stderr.read() if proc.poll() is not None else url
        with urllib.request.urlopen(url, timeout=10) as r:
            html = r.read().decode("utf-8", "replace")
        assert r.status == 200 and "re_viewer" in html
        assert _listening(web) == ["127.0.0.1"] and _listening(grpc) == ["127.0.0.1"]
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    deadline = time.monotonic() + 10
    while (_listening(web) or _listening(grpc)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _listening(web) and not _listening(grpc), "the rerun server outlived fm-viewer replay"


@pytest.mark.slow
@pytest.mark.browser
def test_web_viewer_shows_the_recording_in_headless_chromium(session_dir):
    from PIL import Image
    from playwright.sync_api import TimeoutError as PlaywrightTimeoutError
    from playwright.sync_api import sync_playwright

    from fm_viewer.replay import ReplayServer

    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with ReplayServer(session_dir, web_port=19500, grpc_port=19600) as srv:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 720, "height": 405})
                page.goto(srv.url, timeout=60_000)
                assert page.title() == "Rerun Viewer"
                # the page renders the recording (which only our gRPC server can have sent it): the
                # camera image, the mask overlay and the turbo depth panel give thousands of colours
                # and saturated pixels; rerun's own UI (grey widgets, blue accents: ~1000 colours,
                # <1 % saturated) and a blank canvas (2 colours) do not.
                deadline = time.monotonic() + 150
                colours = saturated = 0
                shot = b""
                while time.monotonic() < deadline:
                    try:  # on a loaded machine the software rasteriser can stall a screenshot
                        shot = page.screenshot(timeout=60_000)
                    except PlaywrightTimeoutError:
                        continue
                    a = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(np.int64)
                    colours = len(np.unique(a.reshape(-1, 3) @ np.array([1 << 16, 1 << 8, 1])))
                    saturated = float(((a.max(-1) - a.min(-1)) > 100).mean())
                    if colours > 2500 and saturated > 0.03:
                        break
                    time.sleep(2.0)
                (ARTIFACTS / "replay_web_viewer.png").write_bytes(shot)
                assert colours > 2500 and saturated > 0.03, (
                    f"recording not shown: {colours} colours, {saturated:.3f} saturated "
                    f"(screenshot: {ARTIFACTS / 'replay_web_viewer.png'})")
            finally:
                browser.close()
    assert srv.proc.poll() is not None


def test_rerun_server_dies_with_a_killed_replay(session_dir):
    """kill -9 of fm-viewer replay (no chance to clean up) still frees rerun's ports."""
    from fm_viewer.replay import free_port

    web = free_port("127.0.0.1", 19500)
    grpc = free_port("127.0.0.1", 19600)
    proc = subprocess.Popen([sys.executable, "-m", "fm_viewer.cli", "replay", str(session_dir / "session.rrd"),
                             "--web-port", str(web), "--grpc-port", str(grpc)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, RERUN_TELEMETRY_ENABLED="false"))
    try:
        assert proc.stdout.readline().strip().startswith(f"http://127.0.0.1:{web}/")
        assert _listening(web) == ["127.0.0.1"]
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 15
    while (_listening(web) or _listening(grpc)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _listening(web) and not _listening(grpc), "rerun's server outlived a killed fm-viewer replay"
