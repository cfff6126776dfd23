"""The per-device decoder: H.264 access units and IMU batches in, frames with their IMU slice out."""
