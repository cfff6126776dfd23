"""The per-device selector: engine poses (and pixel-free frame metadata) in, the device's pose out."""
