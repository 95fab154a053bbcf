"""``fusionmapping bench-data``: the training data path measured against the model.

A command beside ``fusionmapping bench`` rather than rows of it: the stage benchmark sits with the
evaluation code, which never imports training (``tests/test_architecture.py``), and these rows
time training's own dataset and step. ::

    fusionmapping bench-data                       # the tables below, a few minutes on 2 cores
    fusionmapping bench-data --sizes 96 320 --workers 0 2 --json

Three tables, on the bench's sequence (default: the bundled synthetic one), the shipped F_est
recipe (``fusionmapping/configs/recipe/``: ef2, MobileNetV2, the confidence prior, the LiDAR term, batch 4):

* **loader**: training samples per second through ``torch.utils.data.DataLoader`` with 0, 1 and 2
  worker processes, from the raw files and from a pack (``fusionmapping pack`` of the same frames
  into a temporary folder), at 96x320 and 192x640. The samples come from
  :func:`fusionmapping.train.depth.build_dataset`, the function ``train-depth`` builds its dataset
  with from a :class:`~fusionmapping.train.common.DataConfig` (source ``ROOT:SEQ:A:B`` or
  ``pack:DIR``), in the order training draws them. The frame cache is off: a run over KITTI
  00-10 (22k samples, random order) almost never hits it, and a 30-frame bench sequence would
  hit it on every source frame. Timing starts when the first batch has arrived (worker start-up
  left out).
* **compute**: the training step alone (forward, loss, backward, Adam step on a ready batch, no
  augmentation) in float32 and in bf16 (``--precision bf16``, torch.autocast), timed round-robin
  in one run so the ratio is side by side; and F_est's inference (the shipped weights as the
  pipeline runs them: batch norm folded, channels-last) in both precisions.
* **limits**: per resolution, the loader's best rate against the step's, naming the slower.

Sample counts are small (``--samples``, default 24 per loader row) so the whole suite runs in
a minute or two on a 2-core machine; the tables say how many. Numbers on a shared machine are
noisy: compare the ratios, which are measured in one run.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Literal

import torch

from ..errors import ConfigError

Sizes = tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class DataBenchConfig:
    """Training samples/s from raw files and from packs, against the training step (float32, bf16).

    Example: fusionmapping bench-data --json
    """

    data_root: Path | None = None
    """Data root of the sequence the rows read (None: the bundled synthetic sequence)."""
    sequence: str | None = None
    """Sequence id under ``--data-root``."""
    json: bool = False
    """Print one JSON object instead of the markdown tables."""

    sizes: Sizes = ((96, 320), (192, 640))
    """Network resolutions (height, width)."""
    workers: tuple[int, ...] = (0, 1, 2)
    """DataLoader worker processes per loader row (0: in the training process)."""
    samples: int = 24
    """Samples timed per loader row (after the first batch), rounded up to whole batches of ``batch_size``."""
    frames: int = 30
    """Frames of the sequence the rows draw from (the first N; packed once per resolution)."""
    batch_size: int = 4
    """Samples per step (the shipped recipe's)."""
    step_repeats: int = 2
    """Timed training steps per precision (after one untimed step each)."""
    bf16_sizes: Sizes = ((96, 320),)
    """Resolutions whose training step is also timed in bf16 (on a CPU without bfloat16
    instructions a bf16 step takes several times a float32 one: the rows are kept few)."""
    inference_repeats: int = 3
    """Timed F_est inference passes per precision (after one untimed pass each)."""
    sources: tuple[Literal["raw", "pack"], ...] = ("raw", "pack")
    """Loader rows from the raw files, from a pack, or both."""


@dataclass(frozen=True)
class LoaderRow:
    source: str
    """``raw`` or ``pack``."""
    height: int
    width: int
    workers: int
    samples: int
    """Samples timed."""
    seconds: float
    samples_per_s: float
    samples_per_s_per_worker: float
    """``samples_per_s / max(workers, 1)``."""


@dataclass(frozen=True)
class ComputeRow:
    what: str
    """``train step`` (forward + loss + backward + Adam step) or ``F_est inference``."""
    height: int
    width: int
    batch: int
    precision: str
    repeats: int
    median_ms: float
    min_ms: float
    samples_per_s: float
    """``batch / median``."""
    ratio_to_float32: float | None
    """``median_ms / median_ms`` of the float32 row of the same kind and size (same run)."""


@dataclass
class DataBenchResult:
    sequence: str
    frames: int
    loader: list[LoaderRow] = field(default_factory=list)
    compute: list[ComputeRow] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"sequence": self.sequence, "frames": self.frames, "loader": [asdict(r) for r in self.loader],
                "compute": [asdict(r) for r in self.compute], "notes": self.notes}


def recipe_config(root: Path, sequence: str, frames: int, height: int, width: int, *, pack: Path | None = None):
    """The shipped fused recipe's :class:`~fusionmapping.train.depth.TrainDepthConfig` (its flag
    files, :data:`~fusionmapping.train.common.RECIPE_DIR`: ``common.args`` + ``fused.args``, ef2) at
    ``height`` x ``width`` over frames ``0:frames`` of ``root:sequence`` (or the pack of them),
    ground-truth poses (the bench's synthetic sequence has them; the poses cost nothing per
    sample), no ImageNet download, one thread."""
    import tyro

    from .common import RECIPE_DIR, read_recipe_args
    from .depth import TrainDepthConfig

    source = f"pack:{pack}" if pack is not None else f"{root}:{sequence}:0:{frames}"
    flags = [*read_recipe_args(RECIPE_DIR / "common.args"), *read_recipe_args(RECIPE_DIR / "fused.args"),
             "--fusion", "ef2", "--height", str(height), "--width", str(width), "--no-pretrained",
             "--source", source, "--poses", "gt"]
    config = tyro.cli(TrainDepthConfig, args=flags, config=(tyro.conf.OmitArgPrefixes,))
    return replace(config, cost_probe=False)


def _without_cache(dataset) -> None:
    """Turn the frame cache of every part of a training dataset off (see the module docstring)."""
    for part in getattr(dataset, "parts", [dataset]):
        part.cache.resize(0)


def time_loader(dataset, *, workers: int, samples: int, batch_size: int, seed: int = 0) -> tuple[int, float]:
    """``(samples timed, seconds)`` for ``samples`` samples through a DataLoader with ``workers``
    processes, drawn in training's order (:func:`~fusionmapping.train.common.batch_indices`)
    ``batch_size`` at a time; the clock starts when the first batch has arrived."""
    from .common import batch_indices
    from .datasets import collate_depth

    steps = 1 + max(1, -(-samples // batch_size))
    batches = [batch_indices(s, 0, num_samples=len(dataset), batch_size=batch_size, world_size=1, seed=seed)
               for s in range(steps)]
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=batches, collate_fn=collate_depth,
                                         num_workers=workers)
    it = iter(loader)
    next(it)
    t0 = time.perf_counter()
    n = sum(b.batch_size for b in it)
    return n, time.perf_counter() - t0


def _round_robin(calls: dict[str, Callable[[], None]], repeats: int, warmup: int = 1) -> dict[str, list[float]]:
    """Milliseconds of each call, the calls alternated so that load changes hit them alike."""
    for fn in calls.values():
        for _ in range(warmup):
            fn()
    out: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(repeats):
        for k, fn in calls.items():
            t0 = time.perf_counter()
            fn()
            out[k].append((time.perf_counter() - t0) * 1e3)
    return out


def time_train_step(config, batch, repeats: int, precisions: tuple[str, ...] = ("float32", "bf16")) -> dict[str, list[float]]:
    """ms of :func:`~fusionmapping.train.depth.optimizer_step` on a ready ``batch`` per precision,
    the same model and optimiser for all, round-robin."""
    from .depth import build_model, optimizer_step

    model, optimizer = build_model(config)
    model.train()
    configs = {p: replace(config, precision=p) for p in precisions}
    return _round_robin({p: (lambda c=c: optimizer_step(model, optimizer, batch, c)) for p, c in configs.items()},
                        repeats)


def time_inference(height: int, width: int, repeats: int) -> tuple[dict[str, list[float]], str]:
    """ms of one F_est forward pass (batch 1, scale 0) per precision, as the pipeline runs it; and
    what was run (the shipped ef2 weights, or a fresh ef2 when none ship)."""
    from ..models.depth import DepthNetConfig, FusionDepthNet, load_depth_checkpoint
    from ..pipeline import default_depth_checkpoint
    from .common import autocast

    path = default_depth_checkpoint("ef2")
    if path.is_file():
        net, what = load_depth_checkpoint(path)[0], f"shipped {path.name}"
    else:
        net, what = FusionDepthNet(DepthNetConfig(fusion="ef2", height=height, width=width)), "fresh ef2"
    net = net.eval().to(memory_format=torch.channels_last).fold_batchnorm()
    g = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, height, width, generator=g)
    mask = torch.rand(1, 1, height, width, generator=g) * 30.0
    kw = {"prior_depth_m": mask + 1.0} if net.uses_prior else {}
    cpu = torch.device("cpu")

    def run(precision: str) -> None:
        with torch.inference_mode(), autocast(cpu, precision):
            net(image, mask, scales=1, **kw)

    return _round_robin({p: (lambda p=p: run(p)) for p in ("float32", "bf16")}, repeats), what


def benchmark_data_path(root: Path, sequence: str, config: DataBenchConfig = DataBenchConfig(),
                        report: Callable[[str], None] = lambda _m: None) -> DataBenchResult:
    """Run the three tables of the module docstring on ``root:sequence``."""
    from .datasets import collate_depth
    from .depth import build_dataset

    if config.samples < 1 or config.frames < 3 or config.step_repeats < 1 or config.inference_repeats < 1:
        raise ConfigError("--samples, --step-repeats and --inference-repeats must be positive and --frames at least 3")
    result = DataBenchResult(sequence=sequence, frames=config.frames)
    with tempfile.TemporaryDirectory(prefix="fm-bench-pack-") as tmp:
        for h, w in config.sizes:
            raw_cfg = recipe_config(root, sequence, config.frames, h, w)
            datasets = {}
            if "raw" in config.sources:
                datasets["raw"] = build_dataset(raw_cfg, report=report)
            if "pack" in config.sources:
                folder = _pack(root, sequence, config.frames, h, w, Path(tmp) / f"{h}x{w}", report)
                datasets["pack"] = build_dataset(recipe_config(root, sequence, config.frames, h, w, pack=folder),
                                                 report=report)
            for source, ds in datasets.items():
                _without_cache(ds)
                for nw in config.workers:
                    report(f"loader {source} {h}x{w}, {nw} worker(s)")
                    n, sec = time_loader(ds, workers=nw, samples=config.samples, batch_size=config.batch_size)
                    rate = n / sec if sec > 0 else float("inf")
                    result.loader.append(LoaderRow(source, h, w, nw, n, sec, rate, rate / max(nw, 1)))
            first = next(iter(datasets.values()), None) or build_dataset(raw_cfg, report=report)
            batch = collate_depth([first[i] for i in range(min(config.batch_size, len(first)))])
            report(f"train step {h}x{w}")
            precisions = ("float32", "bf16") if (h, w) in config.bf16_sizes else ("float32",)
            _add_compute(result, "train step", h, w, batch.batch_size,
                         time_train_step(raw_cfg, batch, config.step_repeats, precisions))
    for h, w in config.sizes[:1]:
        report(f"F_est inference {h}x{w}")
        times, what = time_inference(h, w, config.inference_repeats)
        _add_compute(result, "F_est inference", h, w, 1, times)
        result.notes.append(f"F_est inference: {what} run at {h}x{w}, batch norm folded, channels-last, scale 0 only")
    return result


def _pack(root: Path, sequence: str, frames: int, h: int, w: int, out: Path, report) -> Path:
    """Pack frames ``0:frames`` of ``root:sequence`` at ``h`` x ``w`` into ``out`` (the
    ``fusionmapping pack`` defaults: JPEG, the extracted laser)."""
    try:
        from .pack_write import PackConfig, write_pack
    except ImportError as e:   # a checkout without the pack command
        raise ConfigError(f"this version cannot pack ({e}); pass --sources raw") from None
    report(f"packing {root}:{sequence}:0:{frames} at {h}x{w}")
    write_pack(PackConfig(source=f"{root}:{sequence}:0:{frames}", height=h, width=w, out=out, odometry=False,
                          progress=False), report=report)
    return out


def _add_compute(result: DataBenchResult, what: str, h: int, w: int, batch: int, times: dict[str, list[float]]) -> None:
    base = statistics.median(times["float32"])
    for precision, ms in times.items():
        med = statistics.median(ms)
        result.compute.append(ComputeRow(what, h, w, batch, precision, len(ms), med, min(ms), batch * 1e3 / med,
                                         med / base))


def format_data_tables(result: DataBenchResult, threads: int | None = None) -> str:
    """The loader, compute and limits tables as markdown."""
    n = result.loader[0].samples if result.loader else 0
    lines = [f"Training data path on {result.sequence} (frames 0-{result.frames - 1}), the shipped fused recipe; "
             f"{n} samples per loader row, frame cache off, torch threads {threads or torch.get_num_threads()}", "",
             "| source | size | workers | samples | s | samples/s | per worker |", "|---|---|---:|---:|---:|---:|---:|"]
    for r in result.loader:
        lines.append(f"| {r.source} | {r.height}x{r.width} | {r.workers} | {r.samples} | {r.seconds:.2f} | "
                     f"{r.samples_per_s:.1f} | {r.samples_per_s_per_worker:.1f} |")
    ratios = _pack_ratios(result)
    if ratios:
        lines += ["", "Pack / raw samples per second per worker (same size, same workers): "
                  + ", ".join(f"{h}x{w} {nw}w {x:.1f}x" for (h, w, nw), x in ratios.items())]
    lines += ["", "| compute | size | batch | precision | repeats | median ms | min ms | samples/s | ratio to float32 |",
              "|---|---|---:|---|---:|---:|---:|---:|---:|"]
    for r in result.compute:
        lines.append(f"| {r.what} | {r.height}x{r.width} | {r.batch} | {r.precision} | {r.repeats} | {r.median_ms:.1f} | "
                     f"{r.min_ms:.1f} | {r.samples_per_s:.1f} | {r.ratio_to_float32:.2f} |")
    lines += ["", "| size | best loader (samples/s) | train step float32 (samples/s) | limits |", "|---|---|---:|---|"]
    for (h, w), (loader, step) in _limits(result).items():
        name = f"{loader.source}, {loader.workers} worker(s): {loader.samples_per_s:.1f}"
        limit = "the loader" if loader.samples_per_s < step.samples_per_s else "the step's compute"
        lines.append(f"| {h}x{w} | {name} | {step.samples_per_s:.1f} | {limit} |")
    lines += [f"\n{note}" for note in result.notes]
    return "\n".join(lines)


def _pack_ratios(result: DataBenchResult) -> dict[tuple[int, int, int], float]:
    raw = {(r.height, r.width, r.workers): r for r in result.loader if r.source == "raw"}
    return {k: r.samples_per_s_per_worker / raw[k].samples_per_s_per_worker
            for r in result.loader if r.source == "pack" and (k := (r.height, r.width, r.workers)) in raw}


def _limits(result: DataBenchResult) -> dict[tuple[int, int], tuple[LoaderRow, ComputeRow]]:
    out = {}
    for r in result.compute:
        if r.what != "train step" or r.precision != "float32":
            continue
        rows = [x for x in result.loader if (x.height, x.width) == (r.height, r.width)]
        if rows:
            out[(r.height, r.width)] = (max(rows, key=lambda x: x.samples_per_s), r)
    return out


def main(argv: list[str], prog: str = "fusionmapping bench-data") -> int:
    import json
    import logging

    import tyro

    from ..data.selection import SequenceArgs, resolve_sequence

    config = tyro.cli(DataBenchConfig, args=argv, prog=prog)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    root, seq_id = resolve_sequence(SequenceArgs(data_root=config.data_root, sequence=config.sequence))
    result = benchmark_data_path(root, seq_id, config)
    print(json.dumps(result.as_dict(), indent=2) if config.json else format_data_tables(result))
    return 0
