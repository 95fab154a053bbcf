"""One sequence resolver and one frame syntax for every command (fusionmapping.data.selection)."""

from __future__ import annotations

import json

import pytest
from _session_data import small_sequence

import fusionmapping as fm
from fusionmapping.errors import ConfigError, DataError


def _command_configs() -> dict[str, type]:
    from fm_viewer.bench import BenchConfig
    from fm_viewer.cli import ServeConfig
    from fm_viewer.record import RecordConfig
    from fusionmapping.commands import InfoConfig
    from fusionmapping.evaluation.bench import BenchCommand
    from fusionmapping.evaluation.evaluate import EvalConfig
    from fusionmapping.evaluation.figures_cli import FiguresConfig
    from fusionmapping.odometry.cli import OdometryCommand

    return {"info": InfoConfig, "odometry": OdometryCommand, "bench": BenchCommand, "eval": EvalConfig,
            "figures": FiguresConfig, "fm-viewer": ServeConfig, "record": RecordConfig, "viewer bench": BenchConfig}


def test_every_command_resolves_its_sequence_the_same_way(monkeypatch, tmp_path):
    root, seq_id = small_sequence()
    monkeypatch.setenv("KITTI_ROOT", str(root))
    for name, cls in _command_configs().items():
        assert issubclass(cls, fm.SequenceArgs), name
        assert fm.resolve_sequence(cls(sequence=seq_id)) == (root, seq_id), name        # $KITTI_ROOT
        assert fm.resolve_sequence(cls(data_root=root)) == (root, seq_id), name         # the one sequence
    monkeypatch.delenv("KITTI_ROOT")
    with pytest.raises(ConfigError, match=r"KITTI_ROOT is not set"):
        fm.resolve_sequence(fm.SequenceArgs(sequence=seq_id))
    with pytest.raises(DataError, match=r"data root not found \(looked for sequence '05' there\)"):
        fm.resolve_sequence(fm.SequenceArgs(data_root=tmp_path / "nowhere", sequence="05"))
    with pytest.raises(ConfigError, match=r"--sequence is needed for .* \(sequences: none found\)"):
        fm.resolve_sequence(fm.SequenceArgs(data_root=tmp_path))


def test_info_honours_kitti_root(monkeypatch, capsys):
    """A user who set $KITTI_ROOT for fm-viewer gets the same sequence from fusionmapping info."""
    from fusionmapping.cli import main

    root, seq_id = small_sequence()
    monkeypatch.setenv("KITTI_ROOT", str(root))
    assert main(["info", "--sequence", seq_id, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["sequence"] == seq_id


def test_one_frame_syntax():
    parse = fm.parse_frames
    assert parse(None, 6) == parse(":", 6) == [0, 1, 2, 3, 4, 5]
    assert parse("1:4", 6) == [1, 2, 3] and parse("0:6:2", 6) == [0, 2, 4] and parse("::3", 6) == [0, 3]
    assert parse("4,1", 6) == [1, 4] and parse("0:2,4:", 6) == [0, 1, 4, 5] and parse("-1", 6) == [5]
    with pytest.raises(ConfigError, match=r"--frames 9: frame 9 out of range, the sequence has 6 frames \(0\.\.5\)"):
        parse("0:9", 6)
    with pytest.raises(ConfigError, match="selects no frame of the 6-frame sequence"):
        parse("4:2", 6)
    for bad in ("a", "1:2:0", "1:2:3:4", ",", ""):
        with pytest.raises(ConfigError, match="is not a frame selection: use A:B"):
            parse(bad, 6)


def test_record_every_applies_after_the_selection():
    from fm_viewer.record import parse_range

    assert parse_range("0:6", 6, every=2) == [0, 2, 4] == parse_range("0:6:2", 6)
    with pytest.raises(ConfigError, match="--every must be >= 1"):
        parse_range(":", 6, every=0)
