"""Reliability on real data folders (issue 16), each case on a temporary copy of real KITTI frames:
a truncated scan or a garbage PNG costs only its own frame (readers, odometry, Map_t, eval,
figures, record, the viewer); outputs are checked before any work and a write error is one line;
symlinked sequence folders and frames open; a recording killed with SIGKILL leaves ``latest``
alone, replays as partial and is completed by ``--resume``; the smaller items (one log line for
an expected DataError, "not a folder", one frame-range wording).

Skipped when ../shared/kitti-real is absent (FM_KITTI_REAL overrides the path).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fusionmapping import cli
from fusionmapping.data import FrameSkips, open_sequence, readable_frames
from fusionmapping.errors import ConfigError, DataError, OutputError

ROOT = Path(__file__).resolve().parents[1]
KITTI_REAL = Path(os.environ.get("FM_KITTI_REAL") or ROOT.parent / "shared" / "kitti-real")
DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_unknown_sync"
RAW_DATE_DIR = KITTI_REAL / "raw" / DATE
ODO_SEQ_DIR = KITTI_REAL / "odometry" / "sequences" / "04"
NUM = 6
"""Frames of the raw drive copied (0..5): enough for kiss-icp, Map_t and a few skipped frames."""

pytestmark = [
    pytest.mark.kitti,
    pytest.mark.skipif(not (RAW_DATE_DIR / DRIVE).is_dir() or not ODO_SEQ_DIR.is_dir(),
                       reason=f"real KITTI frames not found at {KITTI_REAL} (set FM_KITTI_REAL)"),
]


def _img(d: Path, i: int) -> Path:
    return d / "image_02" / "data" / f"{i:010d}.png"


def _bin(d: Path, i: int) -> Path:
    return d / "velodyne_points" / "data" / f"{i:010d}.bin"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """A copy of the real raw drive's calibration and frames 0..5 (real bytes), made once."""
    root = tmp_path_factory.mktemp("kitti-raw")
    dd = root / DATE
    (dd / DRIVE / "image_02" / "data").mkdir(parents=True)
    (dd / DRIVE / "velodyne_points" / "data").mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(RAW_DATE_DIR / name, dd / name)
    for i in range(NUM):
        shutil.copy(_img(RAW_DATE_DIR / DRIVE, i), _img(dd / DRIVE, i))
        shutil.copy(_bin(RAW_DATE_DIR / DRIVE, i), _bin(dd / DRIVE, i))
    return root


@pytest.fixture
def raw(pristine, tmp_path, monkeypatch) -> tuple[Path, Path]:
    """(data root, drive folder): a fresh copy per test, and a private user cache."""
    root = tmp_path / "raw"
    shutil.copytree(pristine, root)
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))
    return root, root / DATE / DRIVE


def _truncate(path: Path, nbytes: int = 7) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:-nbytes])


def _garbage_png(path: Path) -> None:
    path.write_bytes(b"this is not a PNG at all" * 10)


def _one_error_line(err: str, *needles: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, err
    assert "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# ---- 1. a bad frame costs one frame -----------------------------------------------------------

def test_truncated_bin_and_garbage_png_cost_only_their_frames(raw, capsys):
    root, d = raw
    good = open_sequence(root, DRIVE)
    expected = {i: good[i] for i in (0, 3, 5)}
    _truncate(_bin(d, 4))
    _garbage_png(_img(d, 2))
    seq = open_sequence(root, DRIVE)                     # the drive still opens
    assert len(seq) == NUM and seq.calib.image_size == (1242, 375)
    for i, f in expected.items():                        # readable frames are untouched
        got = seq[i]
        np.testing.assert_array_equal(got.points_velo, f.points_velo)
        np.testing.assert_array_equal(got.image, f.image)
    with pytest.raises(DataError, match=r"0000000004\.bin: truncated or corrupt: .* not a multiple of 16"):
        seq[4]
    with pytest.raises(DataError, match=r"0000000002\.png: corrupt PNG"):
        seq[2]
    assert len(seq.load_points(2)) > 100_000             # frame 2's scan alone is fine
    ok, skipped = readable_frames(seq)
    assert ok == [0, 1, 3, 5]
    assert [i for i, _ in skipped] == [2, 4]
    assert "0000000002.png" in skipped[0][1] and "0000000004.bin" in skipped[1][1]
    assert readable_frames(seq, [5, 4, 3], decode=True) == ([5, 3], [(4, skipped[1][1])])
    # `info --check` names every unreadable frame
    assert cli.main(["info", "--data-root", str(root), "--sequence", DRIVE, "--check"]) == 2
    _one_error_line(capsys.readouterr().err, "2 of 6 frames cannot be read (frames 2, 4)", "0000000002.png")


def test_first_frame_corrupt_still_opens_and_no_readable_frame_is_refused(raw, capsys):
    root, d = raw
    _garbage_png(_img(d, 0))
    _truncate(_bin(d, 1))
    seq = open_sequence(root, DRIVE)
    assert seq.size_image == _img(d, 1) and seq[2].image.shape == (375, 1242, 3)
    for i in range(NUM):
        if i != 1:                                       # frame 1 is truncated already
            _truncate(_bin(d, i), 3)
    with pytest.raises(DataError, match=r"no readable scan among its 6 scans \(first: .*0000000000\.bin"):
        open_sequence(root, DRIVE)
    assert cli.main(["info", "--data-root", str(root), "--sequence", DRIVE]) == 2
    _one_error_line(capsys.readouterr().err, "no readable scan")


def test_frame_skips_warn_once_per_frame_and_refuse_an_empty_run(caplog):
    skips = FrameSkips("eval", "seq")
    with caplog.at_level(logging.WARNING):
        skips.add(4, DataError("/x/4.bin", "truncated\nsecond line"))
        skips.add(4, DataError("/x/4.bin", "again"))
    assert skips.skipped == [(4, "/x/4.bin: truncated")]
    assert [r.getMessage() for r in caplog.records] == ["eval: skipping frame 4 of seq: /x/4.bin: truncated"]
    assert skips.as_json() == [{"index": 4, "reason": "/x/4.bin: truncated"}]
    skips.require_some(1, "/x")
    with pytest.raises(DataError, match="no readable frame among the 1 frame"):
        skips.require_some(0, "/x")


def test_odometry_and_map_treat_an_unreadable_scan_as_a_gap(raw, capsys, caplog):
    from fusionmapping.data.localmap import LocalMapConfig, build_local_map

    root, d = raw
    _truncate(_bin(d, 3))
    assert cli.main(["odometry", "--data-root", str(root), "--sequence", DRIVE, "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert report["num_frames"] == NUM and report["num_skipped"] == 1
    assert report["skipped_frames"][0]["index"] == 3 and "0000000003.bin" in report["skipped_frames"][0]["reason"]
    assert "odometry: skipping frame 3 of" in caplog.text and "Traceback" not in err + caplog.text
    # the cached run says the same
    assert cli.main(["odometry", "--data-root", str(root), "--sequence", DRIVE, "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["cached"] and again["skipped_frames"] == report["skipped_frames"]

    seq = open_sequence(root, DRIVE)
    lm = build_local_map(seq, 5, np.tile(np.eye(4), (NUM, 1, 1)), LocalMapConfig(num_scans=4))
    assert lm.frame_indices == [5, 4, 2] and [k for k, _ in lm.skipped] == [3]
    merged = sum(len(seq.load_points(k)) for k in (5, 4, 2))
    assert 0 < len(lm.points_velo) <= merged


def test_eval_skips_unreadable_frames_and_counts_them(raw, capsys, caplog):
    root, d = raw
    _truncate(_bin(d, 4))
    _garbage_png(_img(d, 3))
    args = ["eval", "--data-root", str(root), "--sequence", DRIVE, "--frames", "2:6", "--rows", "laser-only",
            "--no-emd", "--no-progress", "--pose-source", "odometry"]
    assert cli.main(args + ["--json"]) == 0
    out, err = capsys.readouterr()
    res = json.loads(out)
    assert res["num_frames"] == 4 and res["num_evaluated"] == 2 and res["num_skipped"] == 2
    assert [s["index"] for s in res["skipped_frames"]] == [3, 4]
    row = res["rows"][0]
    assert row["name"] == "laser-only" and row["metrics_2d"]["lidar/all/metric"]["abs_rel"] > 0
    assert row["frames_3d"] == 2                          # Map_t built for frames 2 and 5 (gap at 3, 4)
    assert "eval: skipping frame 3 of" in caplog.text and "eval: skipping frame 4 of" in caplog.text
    assert cli.main(args) == 0
    assert "2 skipped as unreadable: 3, 4" in capsys.readouterr().out


def test_figures_and_record_skip_unreadable_frames(raw, tmp_path, capsys, caplog):
    from fm_viewer import record

    root, d = raw
    _truncate(_bin(d, 4))
    out = tmp_path / "figs"
    assert cli.main(["figures", "--data-root", str(root), "--sequence", DRIVE, "--frames", "1,4",
                     "--variants", "laser-only", "--figures", "mask", "--formats", "png", "--out", str(out),
                     "--no-compute-emd", "--pose-source", "odometry"]) == 0
    manifest = json.loads((out / "figures.json").read_text())
    assert manifest["frames"] == [1] and manifest["num_skipped"] == 1
    assert manifest["skipped_frames"][0]["index"] == 4
    assert [e["frame"] for e in manifest["figures"]] == [1]
    assert "figures: skipping frame 4 of" in caplog.text
    assert "skipped 1 unreadable frame(s): 4" in capsys.readouterr().err

    sessions = tmp_path / "sessions"
    assert record.main(["--data-root", str(root), "--sequence", DRIVE, "--frames", "3:6", "--variant", "laser-only",
                        "--no-compute-emd", "--sessions-dir", str(sessions), "--no-progress",
                        "--lidar-max-points", "0"]) == 0
    err = capsys.readouterr().err
    session = (sessions / "latest").resolve()
    run = json.loads((session / "run.json").read_text())
    assert run["status"] == "complete" and run["frame_indices"] == [3, 5] and run["frames_requested"] == [3, 4, 5]
    assert run["num_skipped"] == 1 and run["skipped_frames"][0]["index"] == 4
    assert "record: skipping frame 4 of" in caplog.text and "skipped 1 unreadable frame(s): 4" in err


# ---- 2. outputs checked before work; a write error is one line ----------------------------------

def test_outputs_under_a_file_fail_before_any_work(raw, tmp_path, capsys, monkeypatch):
    import fusionmapping.evaluation.evaluate as ev
    import fusionmapping.evaluation.figures_cli as fig
    from fm_viewer import record

    root, d = raw
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(ev, "evaluate", lambda cfg: pytest.fail("eval computed before checking --output"))
    monkeypatch.setattr(fig, "build_pipeline", lambda *a, **k: pytest.fail("figures computed before checking --out"))
    monkeypatch.setattr(record, "build_pipeline", lambda cfg: pytest.fail("record computed before checking"))

    base = ["--data-root", str(root), "--sequence", DRIVE]
    assert cli.main(["eval", *base, "--output", str(blocker / "res.json")]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    _one_error_line(err, str(blocker / "res.json"), "is a file, not a folder")
    assert cli.main(["figures", *base, "--frames", "1", "--out", str(blocker / "figs")]) == 2
    _one_error_line(capsys.readouterr().err, str(blocker / "figs"), "is a file, not a folder")
    assert cli.main(["odometry", *base, "--poses-out", str(blocker / "poses.txt")]) == 2
    _one_error_line(capsys.readouterr().err, str(blocker / "poses.txt"))
    from fm_viewer.cli import main as fm_viewer

    assert fm_viewer(["record", *base, "--frames", "0:2", "--variant", "laser-only",
                      "--sessions-dir", str(blocker / "sessions")]) == 2
    _one_error_line(capsys.readouterr().err, str(blocker / "sessions"), "is a file, not a folder")
    assert blocker.read_text() == "not a folder"


def test_output_checks_free_space_and_a_path_under_a_file(tmp_path):
    from fusionmapping.io import check_output_dir, check_output_file

    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()                 # nothing is created by the check
    with pytest.raises(OutputError, match="not enough free space"):
        check_output_dir(tmp_path, need_bytes=10 ** 18)
    with pytest.raises(OutputError, match="is a folder"):
        check_output_file(tmp_path)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match=r"file/a/b\.json: cannot create .* is a file, not a folder"):
        check_output_file(blocker / "a" / "b.json")
    if os.geteuid() != 0:                                  # chmod does not stop root
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(OutputError, match="not writable"):
            check_output_dir(locked / "x")


def test_eval_prints_its_table_when_writing_the_output_fails(raw, tmp_path, capsys, monkeypatch):
    import fusionmapping.evaluation.evaluate as ev

    root, d = raw
    outdir = tmp_path / "results"
    real = ev.evaluate

    def evaluate_then_lose_the_folder(cfg):
        result = real(cfg)
        outdir.rmdir()
        outdir.write_text("the folder became a file while eval ran")
        return result

    monkeypatch.setattr(ev, "evaluate", evaluate_then_lose_the_folder)
    outdir.mkdir()
    assert cli.main(["eval", "--data-root", str(root), "--sequence", DRIVE, "--frames", "4:6", "--rows", "laser-only",
                     "--no-emd", "--no-progress", "--json", "--output", str(outdir / "res.json")]) == 2
    out, err = capsys.readouterr()
    assert json.loads(out)["num_evaluated"] == 2            # the computed table is not lost
    _one_error_line(err, str(outdir / "res.json"), "cannot write")


# ---- 3. symlinked datasets ------------------------------------------------------------------------

def test_symlinked_sequence_folder_and_frames_open(tmp_path, capsys):
    # odometry: sequences/04 -> another disk (a copy of 3 real frames outside the data root)
    elsewhere = tmp_path / "disk2" / "04"
    (elsewhere / "image_2").mkdir(parents=True)
    (elsewhere / "velodyne").mkdir()
    shutil.copy(ODO_SEQ_DIR / "calib.txt", elsewhere / "calib.txt")
    for i in range(3):
        shutil.copy(ODO_SEQ_DIR / "image_2" / f"{i:06d}.png", elsewhere / "image_2" / f"{i:06d}.png")
        shutil.copy(ODO_SEQ_DIR / "velodyne" / f"{i:06d}.bin", elsewhere / "velodyne" / f"{i:06d}.bin")
    root = tmp_path / "kitti"
    (root / "sequences").mkdir(parents=True)
    os.symlink(elsewhere, root / "sequences" / "04")
    seq = open_sequence(root, "04")
    assert len(seq) == 3 and seq[2].image.shape == (370, 1226, 3)
    np.testing.assert_array_equal(seq.load_points(1), np.fromfile(ODO_SEQ_DIR / "velodyne" / "000001.bin",
                                                                 "<f4").reshape(-1, 4))
    assert cli.main(["info", "--data-root", str(root), "--sequence", "04", "--check", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["checked_frames"] == 3

    # raw: every frame file a link to the real (read-only) shared data, outside the data root
    rroot = tmp_path / "raw"
    d = rroot / DATE / DRIVE
    for sub in ("image_02/data", "velodyne_points/data"):
        (d / sub).mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        os.symlink(RAW_DATE_DIR / name, rroot / DATE / name)
    for i in range(3):
        os.symlink(_img(RAW_DATE_DIR / DRIVE, i), _img(d, i))
        os.symlink(_bin(RAW_DATE_DIR / DRIVE, i), _bin(d, i))
    raw_seq = open_sequence(rroot, DRIVE)
    assert readable_frames(raw_seq, decode=True) == ([0, 1, 2], [])
    # what stays refused: ids that leave the root by their own name
    for bad in ("../raw", "/etc", f"{DATE}/../{DRIVE}"):
        with pytest.raises(DataError, match="invalid sequence id"):
            open_sequence(rroot, bad)


# ---- 4. a killed recording ------------------------------------------------------------------------

def _record_cmd(root: Path, sessions: Path, frames: str) -> list[str]:
    return [sys.executable, "-m", "fm_viewer.cli", "record", "--data-root", str(root), "--sequence", DRIVE,
            "--frames", frames, "--variant", "laser-only", "--sessions-dir", str(sessions), "--no-progress",
            "--pose-source", "odometry"]


@pytest.fixture(scope="module")
def killed_recording(pristine, tmp_path_factory) -> tuple[Path, str, dict[str, str]]:
    """A sessions folder holding one complete recording (``latest``) and one killed by SIGKILL after
    two frames; returned as (sessions folder, the killed session's name, the subprocess env). Tests
    work on copies (:func:`_copy_sessions`), so each sees this state."""
    work = tmp_path_factory.mktemp("killed")
    root = work / "raw"
    shutil.copytree(pristine, root)
    sessions = work / "sessions"
    env = dict(os.environ, RERUN_TELEMETRY_ENABLED="false", FM_CACHE_DIR=str(work / "cache"))
    first = subprocess.run(_record_cmd(root, sessions, "0:1") + ["--no-compute-emd"], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    complete = Path(first.stdout.strip().splitlines()[-1])
    proc = subprocess.Popen(_record_cmd(root, sessions, ":"), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)           # with EMD: about a second per real frame
    deadline = time.monotonic() + 240
    killed = None
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            for s in sessions.iterdir():
                m = s / "metrics.json"
                if s.is_dir() and not s.is_symlink() and s != complete and m.is_file():
                    if json.loads(m.read_text())["num_frames"] >= 2:
                        killed = s
            if killed is not None:
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"recording ended early: {proc.stderr.read().decode()[-2000:]}"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    return sessions, killed.name, env


def _copy_sessions(killed_recording, tmp_path: Path) -> tuple[Path, Path, Path, dict[str, str]]:
    """(sessions copy, its complete session, its killed session, env); ``latest`` is a relative link."""
    sessions, name, env = killed_recording
    copy = tmp_path / "sessions"
    shutil.copytree(sessions, copy, symlinks=True)
    complete = (copy / "latest").resolve()
    return copy, complete, copy / name, env


@pytest.mark.slow
def test_killed_recording_keeps_latest_and_replays_as_partial(killed_recording, tmp_path):
    from fm_viewer.replay import recorded_frames, session_note

    sessions, complete, killed, _ = _copy_sessions(killed_recording, tmp_path)
    assert complete != killed.resolve() and json.loads((complete / "run.json").read_text())["status"] == "complete"
    run = json.loads((killed / "run.json").read_text())
    assert run["status"] == "recording"                              # latest never saw the broken one
    held = recorded_frames(killed / "session.rrd")
    done = json.loads((killed / "metrics.json").read_text())["num_frames"]
    assert set(range(done)) <= set(held) and len(held) < NUM
    note = session_note(killed / "session.rrd")
    assert f"holds {len(held)} frame(s) of the {NUM} requested" in note and "--resume" in note


@pytest.mark.slow
def test_record_resume_completes_a_killed_recording_once(killed_recording, tmp_path):
    from _session_data import read_rrd, rerun_cli

    from fm_viewer.replay import session_note

    sessions, _, killed, env = _copy_sessions(killed_recording, tmp_path)
    resumed = subprocess.run([sys.executable, "-m", "fm_viewer.cli", "record", "--resume", str(killed),
                              "--no-progress"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert resumed.returncode == 0, resumed.stderr
    run = json.loads((killed / "run.json").read_text())
    assert run["status"] == "complete" and run["frame_indices"] == list(range(NUM)) and run["resumed"]
    got = read_rrd(killed / "session.rrd")
    assert got.has_footer and got.frames["/world/velo/pl_hat"] == set(range(NUM))
    assert session_note(killed / "session.rrd") is None
    assert (sessions / "latest").resolve() == killed.resolve()
    verify = subprocess.run([str(rerun_cli()), "rrd", "verify", str(killed / "session.rrd")], capture_output=True,
                            text=True, timeout=60, env=env)
    assert verify.returncode == 0, verify.stderr
    again = subprocess.run([sys.executable, "-m", "fm_viewer.cli", "record", "--resume", str(killed)], cwd=ROOT,
                           env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "already complete" in again.stderr


def test_replay_refuses_a_recording_with_no_frames(raw, tmp_path, capsys):
    from fm_viewer.cli import main as fm_viewer
    from fm_viewer.session import new_session_dir, record_session

    out = new_session_dir(tmp_path / "sessions", "nothing")
    summary = record_session(iter(()), out)
    assert summary.status == "empty" and not (tmp_path / "sessions" / "latest").exists()
    assert fm_viewer(["replay", str(out)]) == 2
    _one_error_line(capsys.readouterr().err, "session.rrd", "holds no frames")


# ---- 5. smaller ---------------------------------------------------------------------------------

def test_viewer_shows_a_note_for_a_bad_frame_clears_its_panels_and_logs_one_line(raw, tmp_path, caplog):
    from viewer_helpers import free_port

    from fm_viewer.app import AppConfig, ViewerApp
    from fm_viewer.state import NO_MODEL

    root, d = raw
    _truncate(_bin(d, 4))
    app = ViewerApp(AppConfig(port=free_port(), variant=NO_MODEL, bookmarks=tmp_path / "bm.json",
                              sessions_dir=tmp_path / "sessions", prefetch_all_max=0, lookahead=0))
    try:
        with caplog.at_level(logging.INFO):
            assert app.open(root, DRIVE), app.errors                 # frames 0-3 and 5 can be seen
            app.set_frame(3)
            assert app.wait_drawn(app.opened.state.key(), 120), app.errors
            good_panel = bytes(app.images_gui.img._data)
            app.set_frame(4)
            assert app.wait_drawn(app.opened.state.key(), 120), app.errors
        assert "0000000004.bin" in app.errors["frame"] and "not a multiple of 16" in app.errors["frame"]
        assert "0000000004.bin" in app.status_gui.errors_md.content and app.status_gui.errors_md.visible
        assert bytes(app.images_gui.img._data) != good_panel                # not the previous frame's picture
        assert bytes(app.images_gui.depth._data) == bytes(app.images_gui.img._data) == bytes(app.images_gui.err._data)
        assert "0000000004.bin" in app.model_gui.notes.content
        assert not app.scene.clouds["laser"].visible
        failures = [r for r in caplog.records if "0000000004.bin" in r.getMessage()]
        assert failures and all("Traceback" not in r.getMessage() and r.exc_info is None for r in failures)
        app.set_frame(5)
        assert app.wait_drawn(app.opened.state.key(), 120), app.errors
        assert "frame" not in app.errors and app.scene.clouds["laser"].visible
    finally:
        app.stop()


def test_fm_viewer_data_root_that_is_a_file_says_not_a_folder(tmp_path, capsys):
    from fm_viewer.cli import main as fm_viewer

    f = tmp_path / "passwd"
    f.write_text("root:x:0:0::/root:/bin/sh\n")
    for path in [f] + ([Path("/etc/passwd")] if Path("/etc/passwd").is_file() else []):
        assert fm_viewer(["--data-root", str(path)]) == 2
        _one_error_line(capsys.readouterr().err, str(path), "not a folder")
        assert fm_viewer(["--data-root", str(path), "--sequence", "05"]) == 2
        _one_error_line(capsys.readouterr().err, str(path), "not a folder")


def test_frame_range_errors_use_one_wording(raw, tmp_path, capsys):
    from fm_viewer import record

    root, d = raw
    base = ["--data-root", str(root), "--sequence", DRIVE]
    wanted = f"frame 99 out of range, the sequence has {NUM} frames (0..{NUM - 1})"
    for args in (["info", *base, "--frame", "99"], ["eval", *base, "--frames", "0:99"],
                 ["figures", *base, "--frames", "99", "--out", str(tmp_path / "f")],
                 ["bench", *base, "--frame", "99"]):
        assert cli.main(args) == 2, args
        _one_error_line(capsys.readouterr().err, wanted)
    with pytest.raises(ConfigError, match=wanted.replace("(", r"\(").replace(")", r"\)")):
        record.main([*base, "--frames", "99", "--variant", "laser-only", "--sessions-dir", str(tmp_path / "s")])


def test_a_command_piped_into_head_ends_quietly():
    """``fusionmapping ... | head``: when the reader closes the pipe mid-output, run_main ends with
    exit code 0 and nothing on stderr (no BrokenPipeError traceback), as cat does."""
    code = ("import sys; from fusionmapping.cli import run_main; "
            "sys.exit(run_main(lambda: [print('x' * 100) for _ in range(200_000)] and 0))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout.read(1000) == (b"x" * 100 + b"\n") * 9 + b"x" * 91   # the first lines, as head reads them
    proc.stdout.close()                                                    # head exits
    assert proc.wait(timeout=60) == 0
    assert proc.stderr.read() == b""
