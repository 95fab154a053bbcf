"""scripts/lodo.py: each fold trains on the other drives only and scores the held-out drive's
development frames; the fold table averages over folds."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from fusionmapping.train.sources import SourceSpec

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lodo():
    spec = importlib.util.spec_from_file_location("lodo", REPO / "scripts" / "lodo.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["lodo"] = module
    spec.loader.exec_module(module)
    return module


def _sources(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv) if a == "--source"]


def test_a_fold_never_trains_on_the_drive_it_holds_out(lodo, synth_sequence, tmp_path):
    drives = [SourceSpec(*synth_sequence("urban", 6, seed=s)) for s in (0, 1, 2)]
    args = type("Args", (), dict(recipe=REPO / "fusionmapping" / "configs" / "recipe", steps=200, refine_steps=10, eval_stride=2,
                                 confidence_offset=None))
    for held in drives:
        train = [d for d in drives if d is not held]
        jobs, fold = lodo.fold_jobs(tmp_path, held, train, f"{drives[0].root}:synth", args)
        by_name = {j.name.split(" ", 1)[1]: j for j in jobs}
        for name in ("none", "ef2", "refine"):
            used = _sources(by_name[name].argv)
            assert used and not any(held.sequence in s for s in used), (name, used)
            assert all(any(d.sequence in s for s in used) for d in train)
        ev = by_name["eval"].argv
        assert ev[ev.index("--sequence") + 1] == held.sequence
        assert ev[ev.index("--frames") + 1] == "0:6:2"          # every development frame, every 2nd
        # the evaluation waits for the fold's networks and scores those checkpoints
        assert by_name["eval"].after == [by_name["none"], by_name["ef2"], by_name["refine"]]
        assert ev[ev.index("--ckpt-ef2") + 1] == str(by_name["ef2"].ckpt)
        assert by_name["ef2"].ckpt.name == "average.pt" and by_name["ef2"].done.name == "run.json"
        assert "--prior" in by_name["ef2"].argv
        assert "--prior" not in by_name["none"].argv
        assert fold == tmp_path / f"fold-{held.sequence}"
    # with a confidence offset, F_refine and the evaluation use the ef2 exported with it
    args.confidence_offset = 2.0
    jobs, fold = lodo.fold_jobs(tmp_path, drives[0], drives[1:], f"{drives[0].root}:synth", args)
    by_name = {j.name.split(" ", 1)[1]: j for j in jobs}
    shifted = by_name["ef2 offset 2"]
    assert shifted.after == [by_name["ef2"]] and shifted.ckpt.name == "offset2.pt"
    assert by_name["refine"].after == [shifted] and str(shifted.ckpt) in by_name["refine"].argv
    ev = by_name["eval"].argv
    assert ev[ev.index("--ckpt-ef2") + 1] == str(shifted.ckpt) and ev[ev.index("--output") + 1].endswith("eval-offset2.json")


def test_the_fold_table_averages_each_row_over_the_folds(lodo):
    row = lambda a, e: {"abs_rel": a, "rmse": 2.0, "delta1": 0.9, "emd_m": e}  # noqa: E731
    text = lodo.table({"0005": {"laser-only": row(0.2, 1.0), "ef2": row(0.1, None)},
                       "0013": {"laser-only": row(0.4, 3.0), "ef2": row(0.3, None)}})
    lines = text.splitlines()
    assert "| mean | laser-only | 0.300 | 2.00 | 0.900 | 2.000 |" in lines
    assert "| mean | ef2 | 0.200 | 2.00 | 0.900 |  |" in lines       # no EMD in any fold: no mean
    assert len(lines) == 2 + 4 + 2
