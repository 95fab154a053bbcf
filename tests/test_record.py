"""Session recording: `fm-viewer record` and `record_session` write a session folder whose .rrd
rerun itself reads back with the expected entities, timelines and frames; a recording killed with
SIGKILL mid-way still opens up to its last flushed frame."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from _session_data import (
    initialised_refine_checkpoint,
    laser_only_pipeline,
    read_component,
    read_points,
    read_rrd,
    rerun_cli,
    small_sequence,
)

ROOT = Path(__file__).resolve().parents[1]

EXPECTED_ENTITIES = {
    "/world", "/world/trajectory", "/world/velo", "/world/velo/lidar", "/world/velo/laser",
    "/world/velo/mask/lower", "/world/velo/mask/upper", "/world/velo/pl_hat",
    "/world/velo/diagnostics/long_tail", "/world/velo/diagnostics/misaligned", "/world/velo/map",
    "/world/velo/cam2", "/world/velo/cam2/image", "/world/velo/cam2/image/rgb",
    "/world/velo/cam2/image/mask", "/world/velo/cam2/image/mask_lower", "/world/velo/cam2/image/mask_upper",
    "/world/velo/cam2/image/depth", "/metrics/eigen/abs_rel", "/metrics/eigen_m/rmse",
    "/metrics/counts/num_long_tail", "/metrics/counts/num_misaligned",
}
PER_FRAME = ["/world/velo", "/world/velo/pl_hat", "/world/velo/cam2/image/rgb", "/world/velo/cam2/image/depth",
             "/world/velo/laser", "/world/velo/map", "/world/trajectory", "/metrics/eigen/abs_rel"]


@pytest.fixture(scope="module")
def seq_root():
    return small_sequence()


@pytest.fixture(scope="module")
def cli_session(seq_root, tmp_path_factory):
    """`fm-viewer record` over frames 1:5 every 2nd (frames 1 and 3), laser-only + an F_refine
    checkpoint found in --checkpoints-dir."""
    from fm_viewer import record

    root, seq_id = seq_root
    sessions = tmp_path_factory.mktemp("sessions")
    ckpts = tmp_path_factory.mktemp("ckpts")
    initialised_refine_checkpoint(ckpts / "refine_laser-only.pt")
    rc = record.main(["--data-root", str(root), "--sequence", seq_id, "--frames", "1:5", "--every", "2",
                      "--variant", "laser-only", "--checkpoints-dir", str(ckpts), "--pose-source", "ground-truth",
                      "--no-compute-emd", "--sessions-dir", str(sessions), "--no-progress"], prog="fm-viewer record")
    assert rc == 0
    return sessions


@pytest.fixture(scope="module")
def cli_fresh(cli_session, seq_root):
    """(session folder, the pipeline's own result for frame 3 with the session's F_refine)."""
    from fusionmapping.data import open_sequence

    session = (cli_session / "latest").resolve()
    ref = json.loads((session / "run.json").read_text())["pipeline"]["refine_checkpoint"]
    fresh = laser_only_pipeline(refine_ckpt=Path(ref["path"])).process(open_sequence(*seq_root), 3)
    return session, fresh


def test_record_cli_writes_a_complete_session(cli_session):
    sessions = cli_session
    latest = sessions / "latest"
    assert latest.is_symlink()
    session = latest.resolve()
    assert session.parent == sessions.resolve() and session.name.endswith("_sess_laser-only+refine")
    assert {p.name for p in session.iterdir()} >= {"session.rrd", "run.json", "metrics.json"}

    run = json.loads((session / "run.json").read_text())
    assert run["status"] == "complete" and run["num_frames"] == 2 and run["frame_indices"] == [1, 3]
    assert set(run["versions"]) >= {"fusionmapping", "torch", "rerun-sdk", "viser"}
    assert run["versions"]["rerun-sdk"].startswith("0.41")
    assert "commit" in run["git"]
    assert run["pipeline"]["variant"] == "laser-only+refine" and run["pipeline"]["depth_checkpoint"] is None
    import hashlib

    ref = run["pipeline"]["refine_checkpoint"]
    assert ref["sha256"] == hashlib.sha256(Path(ref["path"]).read_bytes()).hexdigest()
    assert run["config"]["every"] == 2 and run["config"]["frames"] == "1:5"
    assert run["rrd_bytes"] == (session / "session.rrd").stat().st_size > 0
    assert run["mb_per_frame"] == pytest.approx(run["rrd_bytes"] / 1e6 / 2, abs=1e-3)


def test_record_cli_metrics_are_the_pipelines(cli_fresh):
    """metrics.json holds what the pipeline computes for those frames (deterministic laser-only run)."""
    session, fresh = cli_fresh
    metrics = json.loads((session / "metrics.json").read_text())
    assert [r["index"] for r in metrics["frames"]] == [1, 3]
    row = metrics["frames"][1]
    assert row["abs_rel"] == pytest.approx(fresh.metrics.abs_rel, rel=1e-6)
    assert row["num_long_tail"] == fresh.metrics.num_long_tail
    assert row["num_points_hat"] == len(fresh.pl_hat_velo)
    s = metrics["summary"]["abs_rel"]
    vals = [r["abs_rel"] for r in metrics["frames"]]
    assert s["count"] == 2 and s["mean"] == pytest.approx(np.mean(vals)) and s["max"] == pytest.approx(max(vals))


def test_record_cli_recording_reads_back_through_rerun(cli_fresh):
    """The recording, read back through rerun's own reader, holds the pipeline's clouds and depth."""
    session, fresh = cli_fresh
    rrd = session / "session.rrd"
    got = read_rrd(rrd)
    assert got.has_footer and got.num_blueprints == 1
    missing = EXPECTED_ENTITIES - set(got.rows)
    assert not missing, f"entities missing from the recording: {sorted(missing)}"
    assert {"frame", "time"} <= got.timelines
    for ent in PER_FRAME + ["/world/velo/pl_tilde"]:
        assert got.frames[ent] == {1, 3}, ent
    assert {"/world", "/world/velo/cam2", "/world/velo/cam2/image"} <= got.static
    assert "Pinhole:image_from_camera" in got.components["/world/velo/cam2/image"]
    assert "EncodedImage:blob" in got.components["/world/velo/cam2/image/rgb"]
    assert "EncodedDepthImage:blob" in got.components["/world/velo/cam2/image/depth"]
    assert "Points3D:class_ids" in got.components["/world/velo/pl_hat"]
    assert "LineStrips2D:strips" in got.components["/world/velo/cam2/image/mask_lower"]
    # logged points are the pipeline's: hat PL_t of frame 3 (fewer than the cap, so all of them)
    pts = read_points(rrd, "/world/velo/pl_hat", 3)
    np.testing.assert_allclose(pts, fresh.pl_hat_velo, atol=1e-5)
    np.testing.assert_allclose(read_points(rrd, "/world/velo/pl_tilde", 3), fresh.pl_tilde_velo, atol=1e-5)
    # the depth image is the pipeline's depth, losslessly (uint16, 1/256 m)
    from fm_viewer.rr_log import DEPTH_UNITS_PER_M, depth_to_u16

    blob = read_component(rrd, "/world/velo/cam2/image/depth", "EncodedDepthImage:blob", 3)
    decoded = cv2.imdecode(np.asarray(blob, dtype=np.uint8).reshape(-1), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decoded, depth_to_u16(fresh.depth_m))
    assert np.abs(decoded / DEPTH_UNITS_PER_M - fresh.depth_m).max() <= 0.5 / DEPTH_UNITS_PER_M + 1e-4
    # and rerun's CLI verifies the file
    out = subprocess.run([str(rerun_cli()), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, RERUN_TELEMETRY_ENABLED="false"))
    assert out.returncode == 0, out.stderr


def test_record_session_api_bookmarks_latest_and_failures(seq_root, tmp_path):
    """What the viewer's Record button calls: results it already has, bookmarks, `latest` moves."""
    from fm_viewer.session import new_session_dir, record_session
    from fusionmapping.data import open_sequence

    root, seq_id = seq_root
    seq = open_sequence(root, seq_id)
    pipe = laser_only_pipeline()
    results = [pipe.process(seq, i) for i in (2, 4)]
    first = new_session_dir(tmp_path, "viewer a")
    s1 = record_session(results, first, bookmarks={4: "long tail on the car"}, run_info={"source": "viewer"})
    assert s1.status == "complete" and s1.num_frames == 2 and s1.frame_indices == [2, 4]
    assert (tmp_path / "latest").resolve() == first.resolve()
    run = json.loads((first / "run.json").read_text())
    assert run["bookmarks"] == [{"frame": 4, "note": "long tail on the car"}] and run["source"] == "viewer"
    assert json.loads((first / "bookmarks.json").read_text())["bookmarks"] == run["bookmarks"]
    got = read_rrd(first / "session.rrd")
    assert got.frames["/bookmarks"] == {4}
    # the trajectory is the GT LiDAR path so far: at frame 4 a strip through both poses
    assert got.frames["/world/trajectory"] == {2, 4}

    # a failing producer leaves a readable, marked session; `latest` stays on the last complete one
    def failing():
        yield results[0]
        raise RuntimeError("frame 3 broke")

    second = new_session_dir(tmp_path, "viewer a")
    assert second != first
    with pytest.raises(RuntimeError, match="frame 3 broke"):
        record_session(failing(), second)
    assert (tmp_path / "latest").resolve() == first.resolve()
    run2 = json.loads((second / "run.json").read_text())
    assert run2["status"] == "failed" and run2["num_frames"] == 1 and "frame 3 broke" in run2["error"]
    assert read_rrd(second / "session.rrd").frames["/world/velo/pl_hat"] == {2}


_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    sys.path.insert(0, {tests!r})
    from _session_data import laser_only_pipeline
    from fusionmapping.data import open_sequence
    from fm_viewer.session import record_session
    seq = open_sequence({root!r}, {seq_id!r})
    pipe = laser_only_pipeline()
    def slow():
        for i in range(len(seq)):
            yield pipe.process(seq, i)
            time.sleep(0.3)
    record_session(slow(), Path({out!r}))
""")


@pytest.mark.slow
def test_recording_killed_mid_way_opens_up_to_last_flushed_frame(seq_root, tmp_path):
    root, seq_id = seq_root
    out = tmp_path / "killed"
    script = _KILLED_WRITER.format(tests=str(Path(__file__).parent), root=str(root), seq_id=seq_id, out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env=dict(os.environ, RERUN_TELEMETRY_ENABLED="false"))
    metrics = out / "metrics.json"
    deadline = time.monotonic() + 60
    done = 0
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if metrics.is_file():
                done = json.loads(metrics.read_text())["num_frames"]  # written after the frame's flush
                if done >= 2:
                    break
            time.sleep(0.05)
        assert proc.poll() is None, f"writer ended early: {proc.stderr.read().decode()[-2000:]}"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "recording"  # it really died mid-way

    got = read_rrd(out / "session.rrd")
    assert not got.has_footer  # never closed ...
    flushed = got.frames["/world/velo/pl_hat"]
    assert set(range(done)) <= flushed  # ... yet every frame flushed before the kill is there
    assert flushed <= set(range(done + 1)) and len(flushed) < 6
    assert got.frames["/world/velo/cam2/image/rgb"] >= set(range(done))
    assert {"/world", "/world/velo/cam2/image"} <= got.static

    from fm_viewer.replay import has_footer

    assert not has_footer(out / "session.rrd")


def test_record_cli_bad_input_names_the_problem(seq_root, tmp_path):
    from fm_viewer import record
    from fusionmapping.errors import ConfigError, DataError

    root, seq_id = seq_root
    base = ["--data-root", str(root), "--sequence", seq_id, "--sessions-dir", str(tmp_path), "--no-progress"]
    with pytest.raises(ConfigError, match="out of range"):
        record.main(base + ["--frames", "40", "--variant", "laser-only"])
    with pytest.raises(ConfigError, match="selects no frame"):
        record.main(base + ["--frames", "5:2", "--variant", "laser-only"])
    with pytest.raises(ConfigError, match="depth_ef3.pt"):
        record.main(base + ["--variant", "ef3", "--checkpoints-dir", str(tmp_path)])
    with pytest.raises(DataError):
        record.main(["--data-root", str(tmp_path / "nowhere"), "--sequence", "00", "--sessions-dir", str(tmp_path)])
    assert not any(p.name != "latest" and (p / "session.rrd").exists() for p in tmp_path.iterdir() if p.is_dir())


def test_rerun_colours_are_the_figure_palette():
    import fusionmapping as fm
    from fm_viewer.rr_log import COLORS_RGB

    assert set(COLORS_RGB) == set(fm.PALETTE)
    for k, hexv in fm.PALETTE.items():
        assert COLORS_RGB[k] == tuple(int(hexv[i:i + 2], 16) for i in (1, 3, 5)), k


def test_boundary_polylines_split_on_segments_and_gaps():
    import fusionmapping as fm
    from fm_viewer.rr_log import point_classes

    uv = np.array([[0, 0], [1, 0], [2, 0], [np.nan, np.nan], [4, 0], [5, 0], [6, 0], [7, 0]], np.float32)
    seg = np.array([0, 0, 0, 0, 0, 1, 1, -1])
    strips = fm.boundary_polylines(uv, seg, np.float32)
    assert [s[:, 0].tolist() for s in strips] == [[0, 1, 2], [5, 6]]  # [4] alone is no line; 7 is off-camera
    assert all(s.dtype == np.float32 for s in strips)
    cls = point_classes(np.array([0, 1, 0, 1], bool), np.array([0, 0, 1, 1], bool))
    assert cls.tolist() == [0, 1, 2, 3]


def test_map_decimation_keeps_one_point_per_voxel_and_the_cap():
    from fm_viewer.rr_log import voxel_decimate

    cells = np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    pts = np.repeat(cells * 1.0 + 0.25, 4, axis=0) + np.tile([[0.0, 0.0, 0.0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]],
                                                          (len(cells), 1))
    out = voxel_decimate(pts.astype(np.float32), 1.0, 10_000)
    assert len(out) == len(cells)  # 4 points per 1 m voxel -> 1
    assert len({tuple(v) for v in np.floor(out).astype(int)}) == len(cells)
    assert len(voxel_decimate(pts.astype(np.float32), 1.0, 50)) == 50
    assert len(voxel_decimate(np.full((5, 3), np.nan, np.float32), 1.0, 50)) == 0
