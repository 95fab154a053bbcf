"""Inference cost of the fusion variants side by side: ms/frame, ratio to ``none``, GFLOPs.

Called by ``fusionmapping bench`` (rows of a table) and usable alone::

    python -c "from fusionmapping.evaluation.bench_depth import benchmark_depth_variants as b; \\
               [print(r) for r in b()]"

The variants are timed round-robin (none, ef1, ef2, ef3, none, ...), so a load change on a
shared machine hits them all alike and the ratios stay meaningful; each row reports the median
and the minimum over ``repeats`` calls. FLOPs are counted with
``torch.utils.flop_counter.FlopCounterMode`` (convolutions and matrix products; 1 MAC = 2 FLOPs).

On a shared machine, run it with ``OMP_WAIT_POLICY=PASSIVE`` in the environment (it must be set
before torch is imported): by default torch's OpenMP workers spin while waiting, and when the
cores are oversubscribed two threads then run several times slower than one.
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import torch

from ..models.depth import FUSION_VARIANTS, DepthNetConfig, FusionDepthNet
from ..models.resnet import ResNetName


@dataclass(frozen=True)
class DepthBenchRow:
    """One variant's inference cost (batch of ``batch`` frames, CPU or GPU)."""

    variant: str
    """``none``, ``ef1``, ``ef2`` or ``ef3``."""
    ms_per_frame: float
    """Median wall time of one forward pass divided by the batch size (ms)."""
    ms_per_frame_min: float
    """Fastest forward pass divided by the batch size (ms)."""
    ratio_to_none: float | None
    """``ms_per_frame / ms_per_frame(none)`` (None when ``none`` was not benchmarked)."""
    gflops_per_frame: float
    """Counted GFLOPs of one forward pass per frame."""
    params_m: float
    """Parameters (millions)."""
    height: int
    width: int
    batch: int
    threads: int
    """torch intra-op threads used."""
    device: str
    channels_last: bool
    """Whether the models ran in NHWC memory format."""
    load_avg_1m: float | None
    """The machine's 1-minute load average when the timing finished (None where unknown): on a
    shared machine, timings are only comparable at similar load."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def count_gflops(model: torch.nn.Module, *inputs: torch.Tensor) -> float:
    """GFLOPs of ``model(*inputs)`` as counted by ``FlopCounterMode``."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        model(*inputs)
    return counter.get_total_flops() / 1e9


def benchmark_depth_variants(*, height: int = 192, width: int = 640,
                             variants: Sequence[str] = FUSION_VARIANTS, encoder: ResNetName = "resnet18",
                             width_mult: float = 1.0, batch: int = 1, repeats: int = 10, warmup: int = 2,
                             threads: int | None = None, device: str = "cpu", channels_last: bool = True,
                             seed: int = 0) -> list[DepthBenchRow]:
    """Time F_est's forward pass for each fusion variant (random weights, random inputs).

    Args:
        height, width: input resolution (Monodepth2's 192 x 640 by default).
        variants: which variants, in table order.
        encoder, width_mult: the architecture (defaults: the paper's full-width ResNet-18).
        batch: frames per forward pass.
        repeats: timed passes per variant (round-robin over variants).
        warmup: untimed passes per variant first.
        threads: torch intra-op threads (None: leave torch's setting).
        device: ``cpu`` or ``cuda``.
        channels_last: run the models in NHWC memory format (how the pipeline should run them).
        seed: for weights and inputs.
    """
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(seed)
        image = torch.rand(batch, 3, height, width, generator=gen).to(device)
        mask = torch.zeros(batch, 1, height, width)
        band = slice(height // 3, 2 * height // 3)
        mask[..., band, :] = 5.0 + 40.0 * torch.rand(batch, 1, band.stop - band.start, width, generator=gen)
        mask = mask.to(device)
        torch.manual_seed(seed)
        models = {v: FusionDepthNet(DepthNetConfig(fusion=v, encoder=encoder, width_mult=width_mult,
                                                   height=height, width=width)).to(device).eval()
                  for v in variants}
        if channels_last:
            models = {v: m.to(memory_format=torch.channels_last) for v, m in models.items()}
        gflops = {v: count_gflops(m, image, mask) / batch for v, m in models.items()}
        times: dict[str, list[float]] = {v: [] for v in variants}

        def one(v: str) -> float:
            if device != "cpu":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            models[v](image, mask)
            if device != "cpu":
                torch.cuda.synchronize()
            return time.perf_counter() - t0

        with torch.inference_mode():
            for _ in range(warmup):
                for v in variants:
                    one(v)
            for _ in range(repeats):
                for v in variants:
                    times[v].append(one(v))
        ms = {v: 1000.0 * statistics.median(t) / batch for v, t in times.items()}
        load = _load_avg()
        base = ms.get("none")
        return [DepthBenchRow(variant=v, ms_per_frame=ms[v], ms_per_frame_min=1000.0 * min(times[v]) / batch,
                              ratio_to_none=(ms[v] / base) if base else None, gflops_per_frame=gflops[v],
                              params_m=sum(p.numel() for p in models[v].parameters()) / 1e6,
                              height=height, width=width, batch=batch, threads=torch.get_num_threads(),
                              device=device, channels_last=channels_last, load_avg_1m=load)
                for v in variants]
    finally:
        torch.set_num_threads(old_threads)


def _load_avg() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def format_rows(rows: list[DepthBenchRow]) -> str:
    """A small markdown table of :func:`benchmark_depth_variants` rows."""
    lines = ["| variant | ms/frame (median) | ms/frame (min) | x none | GFLOPs/frame | params (M) |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        ratio = f"{r.ratio_to_none:.2f}" if r.ratio_to_none is not None else "-"
        lines.append(f"| {r.variant} | {r.ms_per_frame:.1f} | {r.ms_per_frame_min:.1f} | {ratio} | "
                     f"{r.gflops_per_frame:.2f} | {r.params_m:.2f} |")
    return "\n".join(lines)
