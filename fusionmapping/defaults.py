"""Defaults that several configs share, in a module that imports nothing heavy.

``PipelineConfig`` (torch), the configs of ``fusionmapping eval``, ``train-refine`` and
``fm-viewer record`` and the viewer's panels read them from here, so that a module which imports
no torch can use them too.
"""

PSEUDO_LIDAR_STRIDE = 4
"""Back-project every 4th pixel in u and v: ~29k points on a KITTI-sized image (about what an
HDL-64E returns inside the camera's view), and the stride F_refine is trained at (its Eq. 9
neighbours come from the pixel grid, so it should run at the spacing it learnt)."""

MAX_DEPTH_M = 80.0
"""Deepest depth anything is evaluated, back-projected or drawn at (metres; KITTI's evaluation cap)."""

MIN_PSEUDO_LIDAR_DEPTH_M = 0.5
"""Pixels nearer than this (metres) are not back-projected into pseudo-LiDAR."""

MAP_MARGIN_PX = 80.0
"""Map_t "in view" is Map_t inside camera 2's frustum widened by this many pixels on every side
(~6 degrees at KITTI's focal length), for the pipeline's errors and F_refine's training alike."""
