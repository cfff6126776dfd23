"""The per-space global map: every device's keyframes placed in one frame, alignments and anchors published."""
