"""Training of the two networks (paper Sec. III-B, III-C).

    sources    which sequences, frames and sampling weights a run draws from (``--source``)
    common     what both commands share: DataConfig, camera poses, the seeded sample walk, torchrun
    datasets   F_est samples: target, neighbours, 3D-Mask, relative poses, sparse LiDAR depth
    augment    colour jitter and horizontal flip of whole batches (Monodepth2's)
    losses     the photometric reprojection loss, smoothness, the LiDAR and 3D-Mask terms
    depth      ``fusionmapping train-depth`` (F_est)
    refine     ``fusionmapping train-refine`` (F_refine behind a frozen F_est, Eq. 8-12)

Nothing outside ``train`` imports it: inference (:mod:`fusionmapping.pipeline`) needs only the
models and their checkpoints.
"""
