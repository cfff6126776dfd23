"""The vio engine (ours, on gtsam): KLT features, IMU preintegration, an incremental smoother.

Built up in steps; what exists now is the IMU layer (``imu``), checked on real EuRoC data.
"""
