"""The sensor config file (fusionmapping.sensor_config): round trip, the rule that applies it to the
pipeline's configs, and bad files refused in one line naming the file and the field."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fusionmapping.data.laser import LaserConfig, extract_laser_scan, laser_config_for
from fusionmapping.errors import ConfigError, DataError
from fusionmapping.pipeline import Pipeline, PipelineConfig
from fusionmapping.sensor_config import (
    FIELDS,
    SENSOR_CONFIG_FORMAT,
    SensorConfig,
    load_sensor_config,
    save_sensor_config,
    with_sensor_config,
)

ROOT = Path(__file__).resolve().parents[1]


class _Kitti:
    """A sequence as laser_config_for sees one without synth.json (KITTI's platform)."""

    synth_meta = None


class _Synth:
    synth_meta = {"lidar_height_m": 1.5, "laser_height_m": 0.9, "laser_resolution_deg": 0.5}


def test_round_trip_through_the_file(tmp_path):
    s = SensorConfig(laser_height_m=0.4, mask_below_m=0.35, mask_above_m=1.6, map_num_scans=9, stride=3)
    path = save_sensor_config(tmp_path / "sensors" / "00.json", s, sequence="00")
    obj = json.loads(path.read_text())
    assert obj == {"format": SENSOR_CONFIG_FORMAT, "sequence": "00", "laser_height_m": 0.4, "mask_below_m": 0.35,
                   "mask_above_m": 1.6, "map_num_scans": 9, "stride": 3}
    back = load_sensor_config(path)
    assert back == s and hash(back) == hash(s)
    # a partial file keeps only what it sets
    path.write_text(json.dumps({"mask_above_m": 1}))
    assert load_sensor_config(path) == SensorConfig(mask_above_m=1.0)


def test_apply_replaces_exactly_the_named_fields():
    base = PipelineConfig()
    assert SensorConfig().apply(base, _Kitti()) is base           # nothing set: unchanged
    s = SensorConfig(laser_height_m=0.4, mask_below_m=0.3, mask_above_m=1.5, map_num_scans=2, stride=6)
    out = s.apply(base, _Kitti())
    assert out.laser == replace(LaserConfig(), laser_height_m=0.4)
    assert (out.mask.below_m, out.mask.above_m) == (0.3, 1.5)
    assert out.mask.max_gap_deg == base.mask.max_gap_deg           # the rest of the mask stays
    assert out.local_map.num_scans == 2 and out.local_map.crop_radius_m == base.local_map.crop_radius_m
    assert out.stride == 6 and out.diagnostics == base.diagnostics
    # synthetic platforms keep their own laser (resolution, ground) and change only the height
    syn = SensorConfig(laser_height_m=0.4).apply(base, _Synth())
    assert syn.laser == laser_config_for(_Synth(), laser_height_m=0.4)
    assert syn.laser.resolution_deg == 0.5 and syn.laser.ground_z_velo_m == -1.5
    # resolved: every field, the file's value else the platform's
    r = SensorConfig(stride=2).resolved(base, _Synth())
    assert r == SensorConfig(laser_height_m=0.9, mask_below_m=1.2, mask_above_m=0.8, map_num_scans=5, stride=2)
    assert set(FIELDS) == {f for f in vars(r)}


def test_the_laser_plane_moves_with_the_height():
    """A sliced scan at 0.4 m sees what is at 0.4 m: a box 0.6 m tall is hit at 0.4 m, not at 1.2 m."""
    cfg = laser_config_for(_Kitti())
    ground = cfg.ground_z_velo_m
    xs = np.linspace(5, 6, 50)
    box = np.stack([xs, np.zeros_like(xs), np.full_like(xs, ground + 0.4), np.ones_like(xs)], 1)
    wall = np.stack([xs + 10, np.zeros_like(xs), np.full_like(xs, ground + 1.2), np.ones_like(xs)], 1)
    pts = np.concatenate([box, wall]).astype(np.float32)
    low = extract_laser_scan(pts, SensorConfig(laser_height_m=0.4).apply(PipelineConfig(), _Kitti()).laser)
    high = extract_laser_scan(pts, cfg)
    assert low.plane_z_velo_m == pytest.approx(ground + 0.4) and high.plane_z_velo_m == pytest.approx(ground + 1.2)
    assert np.nanmin(low.ranges_m) < 6.1 and np.nanmin(high.ranges_m) > 14.9


@pytest.mark.parametrize("obj, field", [
    ({"laser_height_m": -0.2}, "laser_height_m"),
    ({"laser_height_m": 0}, "laser_height_m"),
    ({"mask_below_m": "high"}, "mask_below_m"),
    ({"mask_above_m": float("nan")}, "mask_above_m"),
    ({"map_num_scans": 0}, "map_num_scans"),
    ({"map_num_scans": 2.5}, "map_num_scans"),
    ({"stride": True}, "stride"),
    ({"mask_below_m": 0, "mask_above_m": 0}, "mask_below_m"),
    ({"laser_hieght_m": 0.4}, "laser_hieght_m"),
    ({"format": "something-else/2"}, "format"),
])
def test_a_bad_field_is_one_line_naming_the_file_and_the_field(tmp_path, obj, field):
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(DataError) as ei:
        load_sensor_config(path)
    msg = str(ei.value)
    assert "\n" not in msg and str(path) in msg and f"'{field}'" in msg, msg


def test_unreadable_files_name_the_file(tmp_path):
    for text, why in (("{not json", "is not JSON"), ("[1, 2]", "expected a JSON object")):
        p = tmp_path / "bad.json"
        p.write_text(text)
        with pytest.raises(DataError, match=why) as ei:
            load_sensor_config(p)
        assert str(p) in str(ei.value)
    with pytest.raises(DataError, match="no such sensor config file"):
        load_sensor_config(tmp_path / "missing.json")
    with pytest.raises(ConfigError, match="'stride'"):
        SensorConfig(stride=0)


def test_with_sensor_config_says_what_the_file_replaced(tmp_path):
    path = save_sensor_config(tmp_path / "s.json", SensorConfig(stride=4, mask_above_m=0.8, map_num_scans=3))
    cfg, notes = with_sensor_config(load_sensor_config(path), PipelineConfig(stride=2), _Kitti(), source=str(path))
    assert cfg.stride == 4 and cfg.local_map.num_scans == 3
    assert notes == [f"{path} sets map_num_scans = 3 (was 5)", f"{path} sets stride = 4 (was 2)"]
    assert with_sensor_config(None, PipelineConfig(), _Kitti(), source="x") == (PipelineConfig(), [])


def test_reconfigured_pipeline_shares_poses_and_networks():
    pipe = Pipeline.laser_only(PipelineConfig(pose_source="ground-truth"))
    other = pipe.reconfigured(SensorConfig(map_num_scans=2).apply(pipe.config, _Kitti()))
    assert other._poses is pipe._poses and other.depth_net is pipe.depth_net
    assert other.config.local_map.num_scans == 2 and pipe.config.local_map.num_scans == 5
    odo = pipe.reconfigured(replace(pipe.config, pose_source="odometry"))
    assert odo._poses is not pipe._poses                    # poses made another way are not shared


@pytest.mark.parametrize("command, extra", [
    (["fusionmapping.cli", "eval"], []),
    (["fusionmapping.cli", "figures"], ["--out", "{tmp}/figures"]),
    (["fm_viewer.cli", "record"], ["--sessions-dir", "{tmp}/sessions"]),
])
def test_commands_refuse_a_bad_sensor_config_in_one_line(tmp_path, command, extra):
    bad = tmp_path / "robot.json"
    bad.write_text(json.dumps({"mask_above_m": -1}))
    argv = [sys.executable, "-m", *command, "--sensor-config", str(bad), *(e.format(tmp=tmp_path) for e in extra)]
    out = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "'mask_above_m'" in lines[0], out.stderr
    assert not (tmp_path / "sessions").exists() and not (tmp_path / "figures").exists()   # refused before any work


def test_the_file_reaches_the_eval_table_and_the_recording(tmp_path):
    """eval with a file scores under the file's setting (its own table, not the default's);
    record keeps the file's values in run.json and runs the pipeline with them."""
    from _session_data import small_sequence

    from fm_viewer.record import main as record_main
    from fusionmapping.evaluation.evaluate import EvalConfig, evaluate

    root, seq = small_sequence()
    path = save_sensor_config(tmp_path / "robot.json", SensorConfig(laser_height_m=0.5, mask_above_m=1.6, stride=8))
    common = dict(data_root=root, sequence=seq, frames="1:2", rows=("laser-only",), pose_source="ground-truth",
                  no_emd=True, progress=False)
    plain = evaluate(EvalConfig(**common))
    robot = evaluate(EvalConfig(**common, sensor_config=path))
    assert plain["sensor_config"] is None and robot["sensor_config"]["stride"] == 8
    m_plain, m_robot = plain["rows"][0]["metrics_2d"], robot["rows"][0]["metrics_2d"]
    assert m_plain != m_robot
    direct = Pipeline.laser_only(load_sensor_config(path).apply(PipelineConfig(pose_source="ground-truth",
                                                                               compute_emd=False), _open(root, seq)))
    assert direct.config.stride == 8 and direct.config.mask.above_m == 1.6

    sessions = tmp_path / "sessions"
    rc = record_main(["--data-root", str(root), "--sequence", seq, "--frames", "1:2", "--variant", "laser-only",
                      "--refine", "False", "--pose-source", "ground-truth", "--no-compute-emd", "--sessions-dir",
                      str(sessions), "--no-progress", "--sensor-config", str(path)], prog="fm-viewer record")
    assert rc == 0
    run = json.loads(((sessions / "latest").resolve() / "run.json").read_text())
    assert run["sensor_config"]["laser_height_m"] == 0.5 and run["sensor_config"]["path"] == str(path)
    pc = run["pipeline"]["config"]
    assert pc["stride"] == 8 and pc["mask"]["above_m"] == 1.6 and pc["laser"]["laser_height_m"] == 0.5


def _open(root, seq):
    from fusionmapping.data import open_sequence

    return open_sequence(root, seq)
