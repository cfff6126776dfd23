"""The direct engine: photometric odometry on inverse-depth keyframes (LSD-SLAM / DSO style), scaled by the IMU."""
