"""Defaults that several configs share, in a module that imports nothing heavy.

``PipelineConfig`` (torch) and the configs of ``fusionmapping eval``, ``train-refine`` and
``fm-viewer record`` all default to the same pseudo-LiDAR stride; they read it from here, which
lets ``fm_viewer.record`` (which imports no torch) do so too.
"""

PSEUDO_LIDAR_STRIDE = 4
"""Back-project every 4th pixel in u and v: ~29k points on a KITTI-sized image (about what an
HDL-64E returns inside the camera's view), and the stride F_refine is trained at (its Eq. 7
neighbours come from the pixel grid, so it should run at the spacing it learnt)."""
