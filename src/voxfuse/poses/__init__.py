"""Camera poses from the sensors: IMU preintegration (imu.py), depth odometry and tracking."""
