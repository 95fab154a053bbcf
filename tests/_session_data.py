"""Shared data for the session tests (record / replay / figures): a small synthetic sequence,
real FusionResults from the laser-only pipeline, and a read-back of .rrd files through rerun's
own API (kept in one helper because that API changes between rerun releases)."""

from __future__ import annotations

import collections
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

SEQ_ID = "sess"
NUM_FRAMES = 6
WIDTH, HEIGHT = 416, 128


def small_sequence() -> tuple[Path, str]:
    """A 6-frame 416x128 urban synthetic sequence, generated once into the cache and reused."""
    from fusionmapping.data.synth import GENERATOR_VERSION, SynthConfig, generate
    from fusionmapping.io import cache_dir

    base = cache_dir() / "test-data"
    root = base / f"sessions_{SEQ_ID}_n{NUM_FRAMES}_{WIDTH}x{HEIGHT}_v{GENERATOR_VERSION}"
    if (root / "sequences" / SEQ_ID / "synth.json").is_file() and (root / "poses" / f"{SEQ_ID}.txt").is_file():
        return root, SEQ_ID
    base.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".sessions-", dir=base))
    try:
        generate(SynthConfig(num_frames=NUM_FRAMES, image_width=WIDTH, image_height=HEIGHT, lidar_columns=512,
                             seed=3, sequence_id=SEQ_ID), tmp, workers=1)
        try:
            os.rename(tmp, root)
        except OSError:  # another test process won the race
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root, SEQ_ID


def laser_only_pipeline(*, laser_source: str = "extracted", refine_ckpt: Path | None = None, stride: int = 4):
    from fusionmapping.pipeline import Pipeline, PipelineConfig

    cfg = PipelineConfig(laser_source=laser_source, pose_source="ground-truth", compute_emd=False, stride=stride)
    return Pipeline.laser_only(cfg, refine_ckpt=refine_ckpt)


def initialised_refine_checkpoint(path: Path, *, seed: int = 0) -> Path:
    """An F_refine checkpoint with freshly initialised weights (behind the laser-only variant):
    its corrections are arbitrary but real, so tilde PL_t differs from hat PL_t."""
    import torch

    from fusionmapping.models.refine import RefineNet, save_refine_checkpoint

    torch.manual_seed(seed)
    save_refine_checkpoint(path, RefineNet(), extra={"depth_variant": "laser-only"})
    return path


# -- reading recordings back -------------------------------------------------------------------
@dataclass
class RrdContents:
    rows: dict[str, int] = field(default_factory=lambda: collections.Counter())
    """Entity path -> rows over all chunks."""
    static: set[str] = field(default_factory=set)
    """Entities with static data."""
    components: dict[str, set[str]] = field(default_factory=lambda: collections.defaultdict(set))
    timelines: set[str] = field(default_factory=set)
    frames: dict[str, set[int]] = field(default_factory=lambda: collections.defaultdict(set))
    """Entity path -> values of the ``frame`` timeline it has data at."""
    num_blueprints: int = 0
    has_footer: bool = True

    def all_frames(self) -> set[int]:
        return set().union(*self.frames.values()) if self.frames else set()


def read_rrd(path: str | Path) -> RrdContents:
    """Everything the tests check about a recording, via ``rerun.chunk.RrdReader``."""
    from rerun.chunk import RrdReader

    out = RrdContents()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rd = RrdReader(str(path))
    out.has_footer = not any("no footer" in str(w.message) for w in caught)
    out.num_blueprints = len(rd.blueprints())
    for ch in rd.stream():
        p = ch.entity_path
        out.rows[p] += ch.num_rows
        rb = ch.to_record_batch()
        out.components[p] |= {n for n in rb.schema.names if ":" in n}
        out.timelines |= set(ch.timeline_names)
        if ch.is_static:
            out.static.add(p)
        if "frame" in rb.schema.names:
            out.frames[p] |= {int(v) for v in rb.column("frame").to_pylist() if v is not None}
    return out


def read_component(path: str | Path, entity: str, component: str, frame: int):
    """The value of ``component`` (e.g. ``Points3D:positions``) logged at ``entity`` for ``frame``
    (a Python list: one row of the component column)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rd = RrdReader(str(path))
    for ch in rd.stream():
        if ch.entity_path != entity:
            continue
        rb = ch.to_record_batch()
        if component not in rb.schema.names or "frame" not in rb.schema.names:
            continue
        for f, value in zip(rb.column("frame").to_pylist(), rb.column(component).to_pylist()):
            if f == frame and value is not None:
                return value
    raise KeyError(f"{entity} has no {component} at frame {frame}")


def read_points(path: str | Path, entity: str, frame: int) -> np.ndarray:
    """Points3D positions logged at ``entity`` for frame ``frame``."""
    return np.asarray(read_component(path, entity, "Points3D:positions", frame), dtype=np.float32).reshape(-1, 3)


def rerun_cli() -> Path:
    from fm_viewer.replay import rerun_binary

    return rerun_binary()


def trained_refine_checkpoint(path: Path, sequence, frames=(1,), *, steps: int = 15, seed: int = 0) -> Path:
    """A tiny F_refine trained behind the laser-only variant for ``steps`` Adam steps with the
    paper's refinement loss (nearest Map_t point) on ``frames``: it really moves points towards
    Map_t, so tilde PL_t differs from (and is closer to the map than) hat PL_t."""
    import torch
    from scipy.spatial import cKDTree

    from fusionmapping.models.refine import RefineConfig, RefineNet, compute_features, refine_loss, save_refine_checkpoint

    torch.manual_seed(seed)
    net = RefineNet(RefineConfig(hidden_xy=(32,), hidden_z=(32,)))
    pipe = laser_only_pipeline()
    data = []
    for i in frames:
        r = pipe.process(sequence, i)
        keep = np.linspace(0, len(r.pl_hat_velo) - 1, min(3000, len(r.pl_hat_velo))).astype(np.int64)
        pl = r.pl_hat_velo[keep]
        f = compute_features(pl, r.laser.points_velo, net.config, laser_plane_z_m=r.laser.plane_z_velo_m)
        mp = np.asarray(r.local_map.points_velo, np.float32)
        data.append((torch.from_numpy(pl), torch.from_numpy(f.f_xy), torch.from_numpy(f.f_z), cKDTree(mp),
                     torch.from_numpy(mp)))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(steps):
        for pl, fxy, fz, tree, mp in data:
            opt.zero_grad()
            loss = refine_loss(net.refine(pl, fxy, fz), tree, mp, max_dist_m=3.0)
            loss.backward()
            opt.step()
    save_refine_checkpoint(path, net, step=steps, extra={"depth_variant": "laser-only"})
    return path
