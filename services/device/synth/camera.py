"""The synthetic camera: pinhole intrinsics with optional radial-tangential distortion.

A distorted image is made by rendering an ideal pinhole image wide enough to cover it and
resampling it through the distortion model (``DistortionResampler``), the same model EuRoC's
``sensor.yaml`` describes (OpenCV's k1, k2, p1, p2).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from arcoord.common.errors import SynthesisError


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics in pixels (OpenCV convention: pixel centres at integer coordinates)."""

    width: int = 640
    height: int = 480
    fx: float = 460.0
    fy: float = 460.0
    cx: float = 319.5
    cy: float = 239.5
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2

    def __post_init__(self):
        if self.width < 16 or self.height < 16 or self.fx <= 0 or self.fy <= 0:
            raise SynthesisError(f"invalid camera {self.width}x{self.height} f=({self.fx}, {self.fy})")

    @classmethod
    def from_fov(cls, width: int = 640, height: int = 480, hfov_deg: float = 70.0, **kw) -> "PinholeCamera":
        """A centred camera of the given horizontal field of view (a phone's main camera is ~65-75 deg)."""
        f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, **kw)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_distorted(self) -> bool:
        return any(abs(c) > 0 for c in self.distortion)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of camera-frame points (N, 3) with z > 0, distortion applied."""
        pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, np.asarray(self.distortion, float))
        return uv.reshape(-1, 2)


class DistortionResampler:
    """Maps an ideal pinhole render onto the distorted image of ``camera``.

    ``render_camera`` is the pinhole camera to render with: same focal length, enlarged so it
    covers every ray of the distorted image; ``apply`` resamples a render into the camera image.
    For an undistorted camera both are the identity.
    """

    def __init__(self, camera: PinholeCamera):
        self.camera = camera
        if not camera.is_distorted:
            self.render_camera = camera
            self._maps = None
            return
        w, h = camera.width, camera.height
        # Normalised coordinates of every pixel of the distorted image.
        grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1)
        norm = cv2.undistortPoints(
            grid.reshape(-1, 1, 2),
            camera.K,
            np.asarray(camera.distortion, float),
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
        ).reshape(h, w, 2)
        lo, hi = norm.reshape(-1, 2).min(axis=0), norm.reshape(-1, 2).max(axis=0)
        pad = 2.0
        x0, y0 = lo[0] * camera.fx - pad, lo[1] * camera.fy - pad
        x1, y1 = hi[0] * camera.fx + pad, hi[1] * camera.fy + pad
        rw, rh = int(np.ceil(x1 - x0)) + 1, int(np.ceil(y1 - y0)) + 1
        self.render_camera = replace(camera, width=rw, height=rh, cx=-x0, cy=-y0, distortion=(0.0,) * 4)
        map_x = (norm[..., 0] * camera.fx + self.render_camera.cx).astype(np.float32)
        map_y = (norm[..., 1] * camera.fy + self.render_camera.cy).astype(np.float32)
        self._maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        # Fixed-point maps floor the coordinate for nearest sampling: keep the float ones for it.
        self._float_maps = (map_x, map_y)

    def apply(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """The distorted camera image from a render of ``render_camera`` (float32 or uint8).

        ``nearest`` samples the nearest render pixel instead of interpolating (for images of ids).
        """
        if self._maps is None:
            return image
        if nearest:
            map_x, map_y = self._float_maps
            return cv2.remap(image, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
