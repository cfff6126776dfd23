"""The per-space global map: every device's keyframes and the space's anchors (alignment comes in a later issue)."""
