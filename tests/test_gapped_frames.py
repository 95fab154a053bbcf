"""Folders as users have them: frame numbers come from the file names, and frames are neighbours
only where those numbers are consecutive (``Sequence.frame_ids`` / ``neighbours``, one rule).

A drive folder holding only some frames (the shared drive 0001: frames 5, 25, 45, 65, 85, with
the drive's whole timestamps files) opens with the right timestamps; photometric samples, Map_t
and odometry never reach across a gap, and where a neighbour is needed and missing the error is
one line. The real-data tests skip when ../shared/kitti-real is absent (``FM_KITTI_REAL``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from kitti_fixtures import write_odometry, write_raw

from fusionmapping import cli
from fusionmapping.data import open_sequence
from fusionmapping.data.localmap import build_local_map, map_frame_indices
from fusionmapping.data.types import consecutive_runs, describe_gaps, neighbour_indices
from fusionmapping.errors import DataError

KITTI_REAL = Path(os.environ.get("FM_KITTI_REAL") or Path(__file__).resolve().parents[1].parent / "shared" / "kitti-real")
RAW_ROOT = KITTI_REAL / "raw"
DRIVE_0001 = "2011_09_26_drive_0001_sync"
DRIVE_UNKNOWN = "2011_09_26_drive_unknown_sync"
needs_0001 = pytest.mark.skipif(not (RAW_ROOT / "2011_09_26" / DRIVE_0001).is_dir(),
                                reason=f"real KITTI drive 0001 not found at {RAW_ROOT} (set FM_KITTI_REAL)")
needs_unknown = pytest.mark.skipif(not (RAW_ROOT / "2011_09_26" / DRIVE_UNKNOWN).is_dir(),
                                   reason=f"real KITTI raw drive not found at {RAW_ROOT} (set FM_KITTI_REAL)")


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))


def _stamp(i: int) -> str:
    return f"2011-09-26 13:02:{25 + i // 10:02d}.{(i % 10) * 103_600_000 + i:09d}"


def _gapped_raw(root: Path, keep: list[int], n_stamps: int | None = None) -> Path:
    """A raw drive folder holding frames ``keep`` of a drive, with the drive's whole timestamps
    file (``n_stamps`` lines, default max(keep) + 1)."""
    n = max(keep) + 1
    d = write_raw(root, n=n, timestamps=[_stamp(i) for i in range(n_stamps or n)])
    for i in set(range(n)) - set(keep):
        (d / "image_02" / "data" / f"{i:010d}.png").unlink()
        (d / "velodyne_points" / "data" / f"{i:010d}.bin").unlink()
    return d


def _seconds(stamps: list[str]) -> np.ndarray:
    ns = np.array([np.datetime64(s.replace(" ", "T"), "ns") for s in stamps]).astype(np.int64)
    return (ns - ns[0]) * 1e-9


# ---- the rule ------------------------------------------------------------------------------------

def test_neighbours_follow_frame_numbers_not_indices():
    ids = np.array([0, 1, 2, 5, 6, 7, 20])
    np.testing.assert_array_equal(neighbour_indices(ids, -1), [-1, 0, 1, -1, 3, 4, -1])
    np.testing.assert_array_equal(neighbour_indices(ids, 1), [1, 2, -1, 4, 5, -1, -1])
    np.testing.assert_array_equal(neighbour_indices(ids, 2), [2, -1, -1, 5, -1, -1, -1])
    assert consecutive_runs(ids) == [(0, 3), (3, 6), (6, 7)]
    assert consecutive_runs(np.arange(4)) == [(0, 4)]
    assert describe_gaps(ids) == "frame 2 is followed by 5, 7 by 20"
    assert describe_gaps(np.arange(4)) == ""
    assert map_frame_indices(5, 5, ids) == [5, 4, 3]       # stops at the gap before frame 5
    assert map_frame_indices(2, 5, ids) == [2, 1, 0]
    assert map_frame_indices(6, 5, ids) == [6]
    assert map_frame_indices(4, 3) == [4, 3, 2]             # without frame numbers: by index


# ---- a gapped folder (synthetic frames) ------------------------------------------------------------

def test_gapped_raw_folder_reads_its_lines_of_the_timestamps(tmp_path):
    keep = [0, 1, 2, 5, 6, 7]
    _gapped_raw(tmp_path, keep, n_stamps=10)
    seq = open_sequence(tmp_path, "2011_09_26_drive_0001_sync")
    assert len(seq) == 6
    np.testing.assert_array_equal(seq.frame_ids, keep)
    full = _seconds([_stamp(i) for i in range(10)])
    np.testing.assert_allclose(seq.timestamps_s, full[keep] - full[keep[0]], atol=1e-9)
    assert seq.consecutive_runs() == [(0, 3), (3, 6)]
    assert seq.neighbour(3, -1) is None and seq.neighbour(2, 1) is None and seq.neighbour(4, -1) == 3
    assert seq[3].name == "0000000005" and seq[3].index == 3


def test_timestamps_file_too_short_for_the_frame_numbers_is_one_line(tmp_path, capsys):
    _gapped_raw(tmp_path, [0, 1, 8, 9], n_stamps=6)
    with pytest.raises(DataError, match=r"timestamps.txt: 6 timestamps, but frame 9 needs line 10 \(line i is frame i\)"):
        open_sequence(tmp_path, "2011_09_26_drive_0001_sync")
    assert cli.main(["info", "--data-root", str(tmp_path), "--sequence", "2011_09_26_drive_0001_sync"]) == 2
    err = capsys.readouterr().err.strip()
    assert "line i is frame i" in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_a_file_with_one_line_per_frame_file_is_taken_line_by_line(tmp_path):
    d = _gapped_raw(tmp_path, [3, 4, 5], n_stamps=6)
    stamps = [_stamp(i) for i in (3, 4, 5)]
    (d / "velodyne_points" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    seq = open_sequence(tmp_path, "2011_09_26_drive_0001_sync")
    np.testing.assert_allclose(seq.timestamps_s, _seconds(stamps), atol=1e-9)


def test_odometry_layout_times_and_poses_by_frame_number(tmp_path):
    poses = np.tile(np.eye(4), (8, 1, 1))
    poses[:, 2, 3] = np.arange(8) * 1.5          # cam0 z forward, 1.5 m per frame
    d = write_odometry(tmp_path, "00", n=8, poses_cam0=poses)
    for i in (3, 4):
        (d / "image_2" / f"{i:06d}.png").unlink()
        (d / "velodyne" / f"{i:06d}.bin").unlink()
    seq = open_sequence(tmp_path, "00")
    np.testing.assert_array_equal(seq.frame_ids, [0, 1, 2, 5, 6, 7])
    np.testing.assert_allclose(seq.timestamps_s, 0.1036 * np.array([0, 1, 2, 5, 6, 7]), atol=1e-9)
    travelled = np.linalg.norm(seq.poses_world_velo[:, :3, 3], axis=1)
    np.testing.assert_allclose(travelled, 1.5 * np.array([0, 1, 2, 5, 6, 7]), atol=1e-6)


def test_no_photometric_sample_and_no_map_across_a_gap(tmp_path, caplog):
    from fusionmapping.train.datasets import DepthDataset

    _gapped_raw(tmp_path, [0, 1, 2, 5, 6, 7])
    seq = open_sequence(tmp_path, "2011_09_26_drive_0001_sync")
    poses = np.tile(np.eye(4), (len(seq), 1, 1))
    poses[:, 2, 3] = seq.frame_ids * 1.0                  # 1 m per frame number
    ds = DepthDataset(seq, poses, height=16, width=32, with_mask=False)
    np.testing.assert_array_equal(ds.targets, [1, 4])     # frames 1 and 6: neither 2 nor 5 has both neighbours
    assert ds.num_gapped == 2
    assert "left out of self-supervision" in caplog.text and "frame 2 is followed by 5" in caplog.text
    sample = ds[1]
    np.testing.assert_allclose(sample.T_source_target[:, 2, 3].numpy(), [1.0, -1.0])   # frames 5 and 7
    lm = build_local_map(seq, 3, np.tile(np.eye(4), (len(seq), 1, 1)))
    assert lm.frame_indices == [3]                          # frame 5's Map_t: frames 4, 3, ... are not there
    assert build_local_map(seq, 5, np.tile(np.eye(4), (len(seq), 1, 1))).frame_indices == [5, 4, 3]


def test_a_folder_without_neighbours_refuses_samples_and_odometry_in_one_line(tmp_path, capsys):
    from fusionmapping.odometry.kiss import load_or_run_odometry
    from fusionmapping.train.datasets import DepthDataset

    _gapped_raw(tmp_path, [5, 25, 45])
    seq = open_sequence(tmp_path, "2011_09_26_drive_0001_sync")
    with pytest.raises(DataError, match=r"no frame has its neighbours \[-1, 1\] in the folder .*frame 5 is followed by 25"):
        DepthDataset(seq, np.tile(np.eye(4), (3, 1, 1)), height=16, width=32, with_mask=False)
    with pytest.raises(DataError, match="no two frames are consecutive"):
        load_or_run_odometry(seq)
    assert cli.main(["odometry", "--data-root", str(tmp_path), "--sequence", "2011_09_26_drive_0001_sync"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no two frames are consecutive (frame numbers 5, 25, 45)" in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err


# ---- the shared drive 0001 ------------------------------------------------------------------------

@pytest.mark.kitti
@needs_0001
def test_drive_0001_opens_with_its_frame_numbers_and_timestamps():
    seq = open_sequence(RAW_ROOT, DRIVE_0001)
    np.testing.assert_array_equal(seq.frame_ids, [5, 25, 45, 65, 85])
    lines = (RAW_ROOT / "2011_09_26" / DRIVE_0001 / "velodyne_points" / "timestamps.txt").read_text().split("\n")
    assert len([s for s in lines if s.strip()]) == 108
    full = _seconds([s for s in lines if s.strip()])
    np.testing.assert_allclose(seq.timestamps_s, full[[5, 25, 45, 65, 85]] - full[5], atol=1e-9)
    assert seq.consecutive_runs() == [(i, i + 1) for i in range(5)]
    assert all(seq.neighbour(i, o) is None for i in range(5) for o in (-1, 1))
    assert seq[2].name == "0000000045" and seq[2].timestamp_s == pytest.approx(full[45] - full[5])


@pytest.mark.kitti
@needs_0001
def test_info_on_drive_0001(capsys):
    import json

    assert cli.main(["info", "--data-root", str(RAW_ROOT), "--sequence", DRIVE_0001, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["num_frames"] == 5 and info["first_frame_number"] == 5 and info["last_frame_number"] == 85
    assert info["consecutive_runs"] == 5 and "frame 5 is followed by 25" in info["gaps"]
    assert info["timestamps_source"] == "velodyne_points/timestamps.txt" and 9.0 < info["hz"] < 11.0


@pytest.mark.kitti
@needs_0001
def test_pipeline_on_drive_0001_has_no_map_t_and_says_why():
    from fusionmapping.pipeline import Pipeline, PipelineConfig

    seq = open_sequence(RAW_ROOT, DRIVE_0001)
    pipe = Pipeline.laser_only(PipelineConfig(compute_metrics=False))
    notes: list[str] = []
    assert pipe.local_map(seq, 0, notes) is None
    assert any("no two frames are consecutive" in n and "no Map_t" in n for n in notes)


# ---- odometry split at a gap (real scans) ----------------------------------------------------------

@pytest.mark.kitti
@pytest.mark.slow
@needs_unknown
def test_odometry_runs_per_run_of_consecutive_frames(tmp_path):
    """Frames 0-5 and 20-25 of the real drive (linked into a temp folder): two kiss-icp runs,
    each the same as on a folder holding that run alone, and a report that says so."""
    from fusionmapping.odometry.cli import summarise
    from fusionmapping.odometry.kiss import load_or_run_odometry

    src = RAW_ROOT / "2011_09_26"

    def link(root: Path, frames) -> None:
        d = root / "2011_09_26" / DRIVE_UNKNOWN
        for sub, ext in (("image_02", "png"), ("velodyne_points", "bin")):
            (d / sub / "data").mkdir(parents=True)
            for i in frames:
                (d / sub / "data" / f"{i:010d}.{ext}").symlink_to(src / DRIVE_UNKNOWN / sub / "data" / f"{i:010d}.{ext}")
        for f in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
            (root / "2011_09_26" / f).symlink_to(src / f)

    frames = [*range(0, 6), *range(20, 26)]
    link(tmp_path / "gapped", frames)
    link(tmp_path / "first", range(0, 6))
    link(tmp_path / "second", range(20, 26))
    gapped = open_sequence(tmp_path / "gapped", DRIVE_UNKNOWN)
    result = load_or_run_odometry(gapped)
    assert result.runs == [(0, 6), (6, 12)]
    np.testing.assert_allclose(result.poses_world_velo[6], np.eye(4), atol=1e-12)   # each run in its own world
    for part, (a, b) in (("first", (0, 6)), ("second", (6, 12))):
        alone = load_or_run_odometry(open_sequence(tmp_path / part, DRIVE_UNKNOWN)).poses_world_velo
        np.testing.assert_allclose(result.poses_world_velo[a:b], alone, atol=1e-9)
    report = summarise(gapped, result)
    assert report["runs"] == [[0, 5], [20, 25]] and "frame 5 is followed by 20" in report["note"]
    steps = np.linalg.norm(np.diff(result.poses_world_velo[:, :3, 3], axis=0), axis=1)
    assert report["path_length_m"] == pytest.approx(steps[:5].sum() + steps[6:].sum(), abs=1e-3)
