"""Bad input: each case gets one DataError naming the file and what is wrong, and the CLI exits
non-zero with ``error: ...`` on stderr (no traceback). Nothing is written to the data root."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from kitti_fixtures import SEQ00_CALIB, snapshot, write_object, write_odometry, write_raw

from fusionmapping import cli
from fusionmapping.data import open_sequence
from fusionmapping.errors import DataError


@pytest.fixture
def odo(tmp_path):
    """A valid 3-frame odometry sequence 00 under tmp_path/data (tmp_path itself stays free for
    things outside the data root)."""
    root = tmp_path / "data"
    d = write_odometry(root, "00", n=3, poses_cam0=np.tile(np.eye(4), (3, 1, 1)))
    return root, d


def _fails(root, seq, *needles, frame: int | None = None, check: bool = False, capsys=None):
    """The reader raises DataError whose message contains every needle, and so does the CLI."""
    with pytest.raises(DataError) as e:
        s = open_sequence(root, seq)
        if frame is not None:
            s[frame]
        if check:
            for i in range(len(s)):
                s.load_frame(i)
    msg = str(e.value)
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    args = ["info", "--data-root", str(root), "--sequence", seq, "--json"]
    if frame is not None:
        args += ["--frame", str(frame)]
    if check:
        args += ["--check"]
    if capsys is not None:
        capsys.readouterr()
        assert cli.main(args) == 2
        out, err = capsys.readouterr()
        assert out == ""
        lines = err.strip().splitlines()
        assert lines[-1].startswith("error: ") and all(n in lines[-1] for n in needles)
        assert "Traceback" not in err
    return e.value


def test_truncated_bin(odo, capsys):
    root, d = odo
    with open(d / "velodyne" / "000001.bin", "ab") as f:
        f.write(b"\x00\x01\x02")
    before = snapshot(root)
    # the sequence opens (a bad scan costs only its frame); reading frame 1 names the file
    assert len(open_sequence(root, "00")) == 3
    err = _fails(root, "00", "000001.bin", "not a multiple of 16", frame=1, capsys=capsys)
    assert err.path == d / "velodyne" / "000001.bin"
    assert snapshot(root) == before


def test_bin_truncated_after_opening(odo):
    root, d = odo
    seq = open_sequence(root, "00")
    (d / "velodyne" / "000002.bin").write_bytes(b"\x00" * 20)
    with pytest.raises(DataError, match=r"000002\.bin.*20 bytes is not a multiple of 16"):
        seq.load_points(2)


def test_missing_bin_is_a_count_mismatch(odo, capsys):
    root, d = odo
    (d / "velodyne" / "000001.bin").unlink()
    err = _fails(root, "00", "000001.bin: not found, but 000001.png exists", "image and scan counts disagree",
                 "3 images", "2 scans", capsys=capsys)
    assert err.path == d / "velodyne" / "000001.bin"


def test_bin_deleted_after_opening(odo):
    root, d = odo
    seq = open_sequence(root, "00")
    (d / "velodyne" / "000002.bin").unlink()
    with pytest.raises(DataError, match=r"000002\.bin: scan file not found"):
        seq[2]


def test_empty_bin(odo, capsys):
    root, d = odo
    (d / "velodyne" / "000000.bin").write_bytes(b"")
    _fails(root, "00", "000000.bin", "empty scan", frame=0, capsys=capsys)
    for i in (1, 2):  # no readable scan at all: the sequence is refused
        (d / "velodyne" / f"{i:06d}.bin").write_bytes(b"")
    _fails(root, "00", "no readable scan among its 3 scans", "000000.bin", "empty scan", capsys=capsys)


def test_calib_without_tr_says_which_zip(odo, capsys):
    root, d = odo
    (d / "calib.txt").write_text("".join(ln + "\n" for ln in SEQ00_CALIB.splitlines() if not ln.startswith("Tr")))
    err = _fails(root, "00", "calib.txt", "'Tr'", "data_odometry_calib", capsys=capsys)
    assert "color" in str(err) and err.path == d / "calib.txt"


def test_calib_without_p2(odo, capsys):
    root, d = odo
    (d / "calib.txt").write_text("".join(ln + "\n" for ln in SEQ00_CALIB.splitlines() if not ln.startswith("P2")))
    _fails(root, "00", "calib.txt", "'P2'", capsys=capsys)


def test_calib_with_short_matrix_and_blank_lines(odo, capsys):
    root, d = odo
    (d / "calib.txt").write_text(SEQ00_CALIB.replace("P2: 7.188560000000e+02 ", "P2: ") + "\n\n")
    _fails(root, "00", "calib.txt", "'P2' should have 12 numbers, found 11", capsys=capsys)


def test_missing_calib(odo, capsys):
    root, d = odo
    (d / "calib.txt").unlink()
    _fails(root, "00", "calib.txt", "not found", capsys=capsys)


def test_image_and_scan_counts_disagree(odo, capsys):
    root, d = odo
    shutil.copy(d / "image_2" / "000002.png", d / "image_2" / "000003.png")
    _fails(root, "00", "velodyne/000003.bin: not found", "4 images", "3 scans", "image and scan counts disagree", capsys=capsys)
    (d / "image_2" / "000003.png").unlink()
    (d / "image_2" / "000000.png").unlink()
    _fails(root, "00", "image_2/000000.png: not found, but 000000.bin exists", capsys=capsys)


def test_times_and_poses_counts_checked(odo, capsys):
    root, d = odo
    (d / "times.txt").write_text("0.0\n0.1\n")
    _fails(root, "00", "times.txt", "2 timestamps", "3 frames", capsys=capsys)
    (d / "times.txt").write_text("0.0\n0.1\n0.2\n")
    (root / "poses" / "00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 4)   # line i is frame i: a longer file is fine
    assert len(open_sequence(root, "00").poses_world_velo) == 3
    (root / "poses" / "00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 2)
    _fails(root, "00", "00.txt", "2 poses", "frame 2 needs line 3", "3 frames", capsys=capsys)
    (root / "poses" / "00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n" * 3)
    _fails(root, "00", "00.txt", "line 1", "12 numbers", capsys=capsys)


def test_corrupt_first_png_costs_only_its_frame(odo, capsys):
    root, d = odo
    (d / "image_2" / "000000.png").write_bytes(b"\x89PNG garbage")
    seq = open_sequence(root, "00")  # the image size comes from the first readable image
    assert seq.calib.image_size == (64, 24) and seq[1].image.shape == (24, 64, 3)
    _fails(root, "00", "000000.png", "corrupt PNG", frame=0, capsys=capsys)
    for i in (1, 2):
        (d / "image_2" / f"{i:06d}.png").write_bytes(b"garbage")
    _fails(root, "00", "no readable image among its 3 images", "000000.png", "corrupt PNG", capsys=capsys)


def test_corrupt_png_found_when_loaded(odo, capsys):
    root, d = odo
    data = (d / "image_2" / "000002.png").read_bytes()
    (d / "image_2" / "000002.png").write_bytes(data[: len(data) // 2])  # truncated
    seq = open_sequence(root, "00")
    seq[1]
    assert len(seq.load_points(2)) == 50  # the scan of that frame is still readable
    _fails(root, "00", "000002.png", "truncated", frame=2, capsys=capsys)
    _fails(root, "00", "000002.png", "truncated", check=True, capsys=capsys)


def test_png_that_opencv_cannot_decode(odo, capsys):
    root, d = odo
    p = d / "image_2" / "000001.png"
    data = bytearray(p.read_bytes())
    data[40:80] = b"\xff" * 40  # damage the image data, keep the header and IEND
    p.write_bytes(bytes(data))
    _fails(root, "00", "000001.png", "corrupt image", frame=1, capsys=capsys)


def test_image_of_another_size(odo):
    root, d = odo
    from kitti_fixtures import frame_image, write_png

    write_png(d / "image_2" / "000001.png", frame_image(1, (32, 24)))
    with pytest.raises(DataError, match=r"000001\.png: image is 32x24 but the sequence's images are 64x24"):
        open_sequence(root, "00")[1]


def test_unknown_sequence_lists_what_exists(odo, capsys):
    root, d = odo
    err = _fails(root, "42", "no sequence '42'", str(root / "sequences" / "42"), "Available here: 00", capsys=capsys)
    assert err.path == root.resolve()


@pytest.mark.parametrize("bad", ["../../etc", "..", "/etc", "00/../../x", ".hidden", "a b", "", "00\n"])
def test_ids_that_are_paths_are_refused(odo, capsys, bad):
    root, d = odo
    _fails(root, bad, "invalid sequence id", capsys=capsys)


def test_symlink_out_of_the_root_is_followed(odo, tmp_path):
    """Links the user put in their data root (sequences/09 -> another disk) are followed."""
    root, d = odo
    outside = write_odometry(tmp_path / "elsewhere", "09", n=2)
    os.symlink(outside, root / "sequences" / "09")
    seq = open_sequence(root, "09")
    assert len(seq) == 2 and seq.data_dir == root / "sequences" / "09"
    np.testing.assert_array_equal(seq.load_points(1), np.fromfile(outside / "velodyne" / "000001.bin", "<f4").reshape(-1, 4))
    # a symlinked file inside a sequence is read through the link
    (d / "velodyne" / "000002.bin").unlink()
    os.symlink(outside / "velodyne" / "000001.bin", d / "velodyne" / "000002.bin")
    np.testing.assert_array_equal(open_sequence(root, "00").load_points(2), seq.load_points(1))


def test_a_name_that_leaves_the_root_is_refused(odo):
    from fusionmapping.data.kitti import ensure_inside

    root, d = odo
    root = root.resolve()
    assert ensure_inside(root, root / "sequences" / "00") == root / "sequences" / "00"
    with pytest.raises(DataError, match="leaves the data root"):
        ensure_inside(root, root / "sequences" / ".." / ".." / "etc")
    with pytest.raises(DataError, match="leaves the data root"):
        ensure_inside(root, Path("/etc/passwd"))


def test_symlink_inside_the_root_is_fine(odo):
    root, d = odo
    os.symlink(d, root / "sequences" / "10")
    assert len(open_sequence(root, "10")) == 3


def test_empty_velodyne_folder(odo, capsys):
    root, d = odo
    for p in (d / "velodyne").iterdir():
        p.unlink()
    _fails(root, "00", "velodyne", "empty", capsys=capsys)


def test_missing_velodyne_folder(odo, capsys):
    root, d = odo
    shutil.rmtree(d / "velodyne")
    _fails(root, "00", "velodyne", "scan folder not found", capsys=capsys)


def test_missing_data_root(tmp_path, capsys):
    _fails(tmp_path / "nope", "00", "nope", "data root not found", capsys=capsys)


def test_non_finite_points_are_dropped(odo):
    root, d = odo
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    pts[2, 0] = np.nan
    pts[5, 3] = np.inf
    pts[7, 1] = -np.inf
    pts.tofile(d / "velodyne" / "000001.bin")
    got = open_sequence(root, "00").load_points(1)
    np.testing.assert_array_equal(got, pts[[0, 1, 3, 4, 6, 8, 9]])


def test_raw_missing_calibration(tmp_path, capsys):
    write_raw(tmp_path, n=2)
    (tmp_path / "2011_09_26" / "calib_velo_to_cam.txt").unlink()
    _fails(tmp_path, "2011_09_26_drive_0001_sync", "calib_velo_to_cam.txt", "not found", capsys=capsys)


def test_raw_bad_timestamps(tmp_path, capsys):
    write_raw(tmp_path, n=2, timestamps=["2011-09-26 13:02:25.964389445", "yesterday"])
    _fails(tmp_path, "2011_09_26_drive_0001_sync", "timestamps.txt", "line 2", capsys=capsys)


def test_object_frame_without_calibration(tmp_path, capsys):
    d = write_object(tmp_path)
    (d / "calib" / "000001.txt").unlink()
    _fails(tmp_path, "object", "calib", "000001.txt", capsys=capsys)


def test_object_calib_without_tr_velo_to_cam(tmp_path, capsys):
    d = write_object(tmp_path)
    p = d / "calib" / "000000.txt"
    p.write_text("".join(ln + "\n" for ln in p.read_text().splitlines() if not ln.startswith("Tr_velo")))
    seq = open_sequence(tmp_path, "object")  # frame 0 alone is unreadable
    assert seq.calib.image_size == (62, 19)
    _fails(tmp_path, "object", "000000.txt", "'Tr_velo_to_cam'", frame=0, capsys=capsys)


def test_synth_laser_without_meta(tmp_path):
    root = tmp_path / "data"
    d = write_odometry(root, "s", n=2)
    (d / "laser_2d").mkdir()
    for i in range(2):
        np.zeros((4, 3), np.float32).tofile(d / "laser_2d" / f"{i:06d}.bin")
    with pytest.raises(DataError, match="laser_plane_z_velo_m"):
        open_sequence(root, "s")


def test_cli_without_sequence_on_a_multi_sequence_root(odo, capsys):
    root, d = odo
    write_odometry(root, "01", n=1)
    assert cli.main(["info", "--data-root", str(root)]) == 2
    err = capsys.readouterr().err
    assert "--sequence is needed" in err and "00, 01" in err


def test_cli_frame_out_of_range(odo, capsys):
    root, d = odo
    assert cli.main(["info", "--data-root", str(root), "--sequence", "00", "--frame", "9"]) == 2
    assert "out of range" in capsys.readouterr().err
