"""LiDAR odometry O_t (paper Sec. III-A): kiss-icp over a sequence's scans.

    kiss     the kiss-icp adapter: OdometryConfig, run_odometry, load_or_run_odometry
    cache    the on-disk cache of runs, keyed by everything the poses depend on
    metrics  KITTI drift over path lengths and ATE against ground-truth poses
    cli      ``fusionmapping odometry``
"""
