"""Scores, diagnostics, the ablation table, figures and benchmarks.

    metrics         Eigen 2D depth metrics; EMD and EFS between point clouds (per frame)
    diagnostics     long-tail and misaligned points: the paper's two problems, per point
    evaluate        ``fusionmapping eval``: the Table-I ablation over a sequence
    figures         paper-style figures (PNG + PDF); figures_cli is ``fusionmapping figures``
    bench           ``fusionmapping bench``: per-stage timings as a table
    bench_depth     the fusion variants' inference cost side by side
    bench_pipeline  the pipeline's bench rows (F_refine, sweeps, nearest-point search, EMD / EFS)

``metrics`` and ``diagnostics`` score one frame and ``figures`` draws one; they sit below
:mod:`fusionmapping.pipeline`, which reports the scores per frame. ``evaluate``, ``figures_cli`` and
the bench modules run the pipeline over many frames and sit above it.
"""
