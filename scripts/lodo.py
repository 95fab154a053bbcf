"""Leave-one-drive-out validation of a training recipe on the real development drives.

    python scripts/lodo.py --work DIR [--recipe fusionmapping/configs/recipe] [--steps 300] [--folds 0005,0013]

Each fold holds out one drive of ``fusionmapping/configs/kitti_development.txt`` and trains, on the
other drives plus the synthetic training sequence, ``none`` and ``ef2`` with the recipe's flags
(``common.args`` + ``none.args`` / ``fused.args``) and then F_refine behind that ef2
(``refine.args``), the ef2 exported first with the confidence offset of ``export.args`` as it
ships. It scores the held-out drive's development frames with ``fusionmapping eval``
(laser-only, none, ef2, ef2+refine; metric depth against the projected LiDAR, EMD against Map_t)
and prints the fold table with the mean over folds. Every recipe choice is made on this table,
never on evaluation-only frames.

Two jobs run at a time, one thread each (two cores); a fold's evaluation overlaps the next fold's
training. Runs, logs and evaluations live under ``--work``; a run or evaluation that finished is
kept, and an interrupted run resumes from its last checkpoint, so rerunning the same command
continues where it stopped. ``$FM_KITTI_REAL`` (default ``../shared/kitti-real``) and
``$FM_KITTI_MORE`` (default ``~/.cache/fusionmapping/kitti-more``, the folder
``../shared/kitti-real/more/lay_out.py`` wrote) locate the drives.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from fusionmapping.cli import run_main
from fusionmapping.errors import ConfigError
from fusionmapping.train.common import RECIPE_DIR, read_recipe_args
from fusionmapping.train.sources import SourceSpec, development_frames, read_sources_file

REPO = Path(__file__).resolve().parents[1]
FM = str(Path(sys.executable).with_name("fusionmapping"))
DRIVES_FILE = REPO / "fusionmapping" / "configs" / "kitti_development.txt"
REFINE_FRAMES_PER_DRIVE = 50
"""F_refine prepares every training frame once (about a second each here): the first 50 frames of
each training drive and 100 synthetic frames give it enough."""
ROWS = ("laser-only", "none", "ef2", "ef2+refine")


def default_roots() -> None:
    """``$FM_KITTI_REAL`` and ``$FM_KITTI_MORE`` with their defaults, for the drives file."""
    cache = Path(os.environ.get("FM_CACHE_DIR") or Path.home() / ".cache" / "fusionmapping")
    os.environ.setdefault("FM_KITTI_REAL", str(REPO.parent / "shared" / "kitti-real"))
    os.environ.setdefault("FM_KITTI_MORE", str(cache / "kitti-more"))


@dataclass
class Job:
    name: str
    argv: list[str]
    log: Path
    done: Path
    """Exists once the job finished (a run's ``run.json``, an evaluation's JSON)."""
    after: list["Job"] = field(default_factory=list)
    ckpt: Path | None = None
    """A training job's checkpoint, for the jobs after it."""
    proc: subprocess.Popen | None = None

    @property
    def finished(self) -> bool:
        return self.done.is_file() and self.proc is None


def run_jobs(jobs: list[Job], slots: int) -> None:
    """Run ``jobs`` (each once its ``after`` jobs are done), ``slots`` at a time."""
    todo = [j for j in jobs if not j.done.is_file()]
    running: list[Job] = []
    while todo or running:
        for j in list(running):
            if j.proc.poll() is not None:
                rc, j.proc = j.proc.returncode, None
                running.remove(j)
                if rc != 0 or not j.done.is_file():
                    for other in running:          # no job outlives the run (a rerun resumes them)
                        other.proc.terminate()
                        other.proc.wait()
                    raise ConfigError(f"{j.name} failed (exit {rc}): see {j.log}")
                print(f"[lodo] {time.strftime('%H:%M:%S')} done {j.name}", flush=True)
        for j in list(todo):
            if len(running) < slots and all(d.done.is_file() and d.proc is None for d in j.after):
                todo.remove(j)
                j.log.parent.mkdir(parents=True, exist_ok=True)
                print(f"[lodo] {time.strftime('%H:%M:%S')} start {j.name}", flush=True)
                j.proc = subprocess.Popen(j.argv, stdout=j.log.open("a"), stderr=subprocess.STDOUT)
                running.append(j)
        time.sleep(2)


def drive_label(spec: SourceSpec) -> str:
    """A short name for a drive: ``0005`` for ``2011_09_26_drive_0005_sync``, ``04`` for odometry 04."""
    parts = spec.sequence.split("_")
    return parts[4] if len(parts) > 4 and spec.sequence.startswith("20") else spec.sequence


def first_frames(spec: SourceSpec, n: int) -> str:
    """``spec`` limited to its first ``n`` development frames (the source syntax)."""
    _, frames, _ = development_frames(spec)
    first = int(frames[0])
    return str(SourceSpec(spec.root, spec.sequence, f"{first}:{min(int(frames[-1]) + 1, first + n)}", spec.weight))


def fold_jobs(work: Path, held: SourceSpec, train: list[SourceSpec], synth: str, args) -> tuple[list[Job], Path]:
    """The jobs of one fold and the path of its evaluation JSON."""
    fold = work / f"fold-{drive_label(held)}"
    common = read_recipe_args(args.recipe / "common.args")
    sources = [a for s in train for a in ("--source", str(s))] + ["--source", synth + "@0.5"]

    def depth(variant: str, own: str) -> Job:
        run = fold / f"depth-{variant}"
        resume = ["--resume"] if (run / "checkpoints" / "last.pt").is_file() else []
        argv = [FM, "train-depth", *common, *read_recipe_args(args.recipe / own), "--steps", str(args.steps),
                "--fusion", variant, *sources, "--run-dir", str(run), *resume]
        # the recipe's weight average once there is one (checkpoints/average.pt), else the last step
        avg = common.index("--average-every") if "--average-every" in common else None
        ckpt = "average.pt" if avg is not None and args.steps >= int(common[avg + 1]) else "last.pt"
        return Job(f"{fold.name} {variant}", argv, fold / f"depth-{variant}.log", run / "run.json",
                   ckpt=run / "checkpoints" / ckpt)

    none, ef2 = depth("none", "none.args"), depth("ef2", "fused.args")
    jobs = [none, ef2]
    tag = offset_tag(args.confidence_offset)
    if args.confidence_offset is not None:  # the fused network as shipped: its confidence offset set
        shifted = ef2.ckpt.with_name(f"offset{args.confidence_offset:g}.pt")
        code = ("from fusionmapping.checkpoint import export_for_release; import torch; "
                f"export_for_release({str(ef2.ckpt)!r}, {str(shifted)!r}, dtype=torch.float32, "
                f"inference={{'confidence_offset': {args.confidence_offset!r}}})")
        ef2 = Job(f"{fold.name} ef2 offset {args.confidence_offset:g}", [sys.executable, "-c", code],
                  fold / "export.log", shifted, after=[ef2], ckpt=shifted)
        jobs.append(ef2)
    refine_run = fold / f"refine-ef2{tag}"
    refine_sources = [a for s in train for a in ("--source", first_frames(s, REFINE_FRAMES_PER_DRIVE))]
    refine_sources += ["--source", synth + ":0:100"]
    resume = ["--resume"] if (refine_run / "checkpoints" / "last.pt").is_file() else []
    refine = Job(f"{fold.name} refine", [FM, "train-refine", "--depth-ckpt", str(ef2.ckpt), *refine_sources,
                                         *read_recipe_args(args.recipe / "refine.args"), "--steps", str(args.refine_steps),
                                         "--run-dir", str(refine_run), *resume],
                 fold / f"refine-ef2{tag}.log", refine_run / "run.json", after=[ef2],
                 ckpt=refine_run / "checkpoints" / "last.pt")
    _, frames, _ = development_frames(held)
    span = f"{int(frames[0])}:{int(frames[-1]) + 1}:{args.eval_stride}"
    common_eval = [FM, "eval", "--data-root", str(held.root), "--sequence", held.sequence, "--frames", span,
                   "--ckpt-none", str(none.ckpt), "--ckpt-ef2", str(ef2.ckpt), "--threads", "1", "--no-progress"]
    out = fold / f"eval{tag}.json"
    if args.refine_steps > 0:
        ev = Job(f"{fold.name} eval", [*common_eval, "--rows", *ROWS, "--ckpt-refine", str(refine.ckpt),
                                       "--output", str(out)], fold / f"eval{tag}.log", out, after=[none, ef2, refine])
    else:  # --refine-steps 0: F_est only (a quicker comparison of F_est recipes)
        ev = Job(f"{fold.name} eval", [*common_eval, "--rows", *ROWS[:-1], "--output", str(out)],
                 fold / f"eval{tag}.log", out, after=[none, ef2])
    # ef2 with the laser's depth pasted inside the 3D-Mask (the pipeline's other keep_laser_depth setting)
    other = fold / f"eval-ef2-keep-laser{tag}.json"
    ev_keep = Job(f"{fold.name} eval ef2 (laser's depth kept in the mask)",
                  [*common_eval, "--rows", "ef2", "--no-emd", "--keep-laser-depth", "--output", str(other)],
                  fold / f"eval-keep-laser{tag}.log", other, after=[ef2])
    return [*jobs, *([refine] if args.refine_steps > 0 else []), ev, ev_keep], fold


def offset_tag(offset: float | None) -> str:
    """File-name suffix of a fold's outputs under a confidence offset ("" without one)."""
    return "" if offset is None else f"-offset{offset:g}"


def recipe_offset(recipe: Path) -> float | None:
    """The ``--confidence-offset`` of the recipe's ``export.args`` (None: the file or the flag absent)."""
    path = recipe / "export.args"
    flags = read_recipe_args(path) if path.is_file() else []
    return float(flags[flags.index("--confidence-offset") + 1]) if "--confidence-offset" in flags else None


def fold_rows(fold: Path, tag: str = "") -> dict[str, dict]:
    """Row name -> {abs_rel, rmse, delta1, emd_m} of a finished fold."""
    rows = {}
    for name, path in (("", fold / f"eval{tag}.json"),
                       (" (laser's depth kept in mask)", fold / f"eval-ef2-keep-laser{tag}.json")):
        for r in json.loads(path.read_text())["rows"]:
            m = r["metrics_2d"].get("lidar/all/metric") or {}
            rows[r["name"] + name] = {"abs_rel": m.get("abs_rel"), "rmse": m.get("rmse"), "delta1": m.get("delta1"),
                                      "emd_m": r.get("emd_m")}
    return rows


def table(results: dict[str, dict[str, dict]]) -> str:
    """The fold table (Markdown): one line per fold and row, then the mean over folds."""
    def f(v, d=3):
        return "" if v is None else f"{v:.{d}f}"
    names = list(next(iter(results.values())))
    lines = ["| held-out drive | row | AbsRel | RMSE (m) | d<1.25 | EMD (m) |", "|---|---|---:|---:|---:|---:|"]
    for drive, rows in results.items():
        lines += [f"| {drive} | {n} | {f(r['abs_rel'])} | {f(r['rmse'], 2)} | {f(r['delta1'])} | {f(r['emd_m'])} |"
                  for n, r in rows.items()]
    for n in names:
        mean = {}
        for k in ("abs_rel", "rmse", "delta1", "emd_m"):
            vals = [rows[n][k] for rows in results.values() if rows.get(n, {}).get(k) is not None]
            mean[k] = sum(vals) / len(vals) if len(vals) == len(results) else None
        lines.append(f"| mean | {n} | {f(mean['abs_rel'])} | {f(mean['rmse'], 2)} | {f(mean['delta1'])} | "
                     f"{f(mean['emd_m'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str = "lodo.py") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the fold runs, logs and tables")
    ap.add_argument("--recipe", type=Path, default=RECIPE_DIR,
                    help="folder with common.args, fused.args, none.args, refine.args")
    ap.add_argument("--steps", type=int, default=300,
                    help="F_est steps per run, none and ef2 alike (scripts/train_weights.sh's STEPS)")
    ap.add_argument("--refine-steps", type=int, default=1000, help="F_refine steps (0: no F_refine, no ef2+refine row)")
    ap.add_argument("--folds", default=None, help="held-out drives to run, e.g. 0005,0013 (default: all)")
    ap.add_argument("--eval-stride", type=int, default=3, help="score every N-th development frame")
    ap.add_argument("--jobs", type=int, default=2, help="jobs at a time (one thread each)")
    ap.add_argument("--synth", type=Path, default=None,
                    help="synthetic training root (sequence 00; default: WORK/urban_s1, generated: urban, 200 frames, "
                         "seed 1, as scripts/train_weights.sh)")
    ap.add_argument("--confidence-offset", type=float, default=None,
                    help="the fused networks' inference-time confidence offset (default: the recipe's export.args)")
    ap.add_argument("--table-only", action="store_true", help="print the table of the folds that finished")
    args = ap.parse_args(argv)
    if args.confidence_offset is None:
        args.confidence_offset = recipe_offset(args.recipe)
    tag = offset_tag(args.confidence_offset)
    default_roots()
    drives = read_sources_file(DRIVES_FILE)
    for d in drives:
        if not d.root.is_dir():
            raise ConfigError(f"{d.root}: development drive {d.sequence} not found (lay it out with "
                              "../shared/kitti-real/more/lay_out.py and set FM_KITTI_MORE, or set FM_KITTI_REAL)")
    wanted = set(args.folds.split(",")) if args.folds else {drive_label(d) for d in drives}
    args.work.mkdir(parents=True, exist_ok=True)
    synth_root = (args.synth or args.work / "urban_s1").resolve()
    if not (synth_root / "sequences" / "00").is_dir() and not args.table_only:
        subprocess.run([FM, "synth", "--scene", "urban", "--frames", "200", "--seed", "1", "--out", str(synth_root)],
                       check=True, stdout=subprocess.DEVNULL)
    jobs, folds = [], {}
    for held in drives:
        if drive_label(held) not in wanted:
            continue
        fj, fold = fold_jobs(args.work, held, [d for d in drives if d is not held], f"{synth_root}:00", args)
        jobs += fj
        folds[drive_label(held)] = fold
    if not args.table_only:
        run_jobs(jobs, args.jobs)
    results = {k: fold_rows(f, tag) for k, f in folds.items() if (f / f"eval{tag}.json").is_file()
               and (f / f"eval-ef2-keep-laser{tag}.json").is_file()}
    if not results:
        raise ConfigError(f"no finished fold under {args.work}")
    text = table(results)
    (args.work / f"lodo{tag}.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
