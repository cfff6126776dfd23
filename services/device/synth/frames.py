"""Renders the camera image of a moving body at a time: exposure planning, sampling, sensor, distortion.

``FrameSynthesizer`` owns one renderer for one scene and camera; it keeps the auto-exposure
state from frame to frame, so frames must be asked for in time order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arcoord.common.geometry import make_transform

from .camera import DistortionResampler, PinholeCamera
from .photometric import AutoExposure, Photometry, Sensor, integrate, plan_exposure
from .render import Renderer
from .scene import Scene

BLURRED_ANISOTROPY = 1.0


@dataclass
class RenderedFrame:
    """One camera image and how it was made."""

    image: np.ndarray  # uint8 (H, W)
    t_center_s: float  # mid-exposure of the middle row, motion time
    exposure_s: float
    gain: float
    samples: int
    image_speed_px_s: float
    depth_m: np.ndarray | None = None  # at t_center_s, undistorted cameras only


class FrameSynthesizer:
    """Camera images of ``motion`` (a BodyMotion) seen through ``T_body_cam`` in ``scene``."""

    def __init__(
        self,
        scene: Scene,
        camera: PinholeCamera,
        photometry: Photometry,
        motion,
        T_body_cam: np.ndarray,
        seed: int = 0,
    ):
        self.camera = camera
        self.photometry = photometry
        self.motion = motion
        self.T_body_cam = np.asarray(T_body_cam, float)
        self._resampler = DistortionResampler(camera)
        self._renderer = Renderer(scene, self._resampler.render_camera)
        self._anisotropy = self._renderer.anisotropy
        self._ae = AutoExposure(photometry)
        self._sensor = Sensor(photometry, camera.width, camera.height, seed)
        self._z_ref_m = 1.0
        self._last_t_s: float | None = None

    @property
    def context(self):
        """The renderer's moderngl context, for other renders along the same frames to share."""
        return self._renderer.context

    def T_world_cam(self, t_s: np.ndarray) -> np.ndarray:
        """Camera poses (N, 4, 4) at motion times (N,)."""
        R, p = self.motion.pose(np.atleast_1d(np.asarray(t_s, float)))
        return make_transform(R, p) @ self.T_body_cam

    def image_speed_px_s(self, t_s: float) -> float:
        """Fastest image motion at ``t_s``: rotation plus translation parallax at the near depth."""
        t = np.array([t_s])
        R_wb, _ = self.motion.pose(t)
        R_bc = self.T_body_cam[:3, :3]
        omega_cam = R_bc.T @ self.motion.angular_velocity_body_rad_s(t)[0]
        v_cam = R_bc.T @ (R_wb[0].T @ self.motion.velocity_m_s(t)[0])
        f = max(self.camera.fx, self.camera.fy)
        # Rotation about the optical axis moves the image corners by |w_z| * half-diagonal.
        half_diag = 0.5 * np.hypot(self.camera.width, self.camera.height)
        rot = f * np.linalg.norm(omega_cam[:2]) + abs(omega_cam[2]) * half_diag
        return float(rot + f * np.linalg.norm(v_cam) / self._z_ref_m)

    def render(self, t_center_s: float, want_depth: bool = False) -> RenderedFrame:
        """The image exposed around ``t_center_s`` (motion time), advancing auto-exposure."""
        p = self.photometry
        speed = self.image_speed_px_s(t_center_s)
        plan = plan_exposure(t_center_s, self._ae.exposure_s, self._ae.gain, speed, self._renderer.camera.height, p)
        poses = self.T_world_cam(plan.sample_times_s)
        mid = len(poses) // 2
        # Anisotropic filtering costs about half of a sample's time on llvmpipe; once several samples
        # smear the image along the motion anyway, trilinear filtering is enough.
        self._renderer.set_anisotropy(BLURRED_ANISOTROPY if len(poses) >= 3 else self._anisotropy)
        radiances = []
        depth = None
        for j, T in enumerate(poses):
            radiance, d = self._renderer.render(T, want_depth=(j == mid))
            radiances.append(radiance)
            if j == mid:
                depth = d
        valid = depth[depth > 0]
        if valid.size:
            self._z_ref_m = float(max(np.percentile(valid, 5), 0.25))
        radiance = integrate(plan, radiances)
        radiance = self._resampler.apply(radiance)
        lighting = float(p.lighting_factor(np.array([t_center_s]))[0])
        image = self._sensor.expose(radiance, plan.exposure_s, plan.gain, lighting)
        dt = 1.0 / 30.0 if self._last_t_s is None else max(t_center_s - self._last_t_s, 1e-3)
        self._last_t_s = t_center_s
        self._ae.update(float(image.mean()) / 255.0, dt)
        exact_depth = None
        if want_depth and not self.camera.is_distorted:
            if len(poses) % 2 == 1 and np.allclose(plan.sample_times_s[mid], t_center_s):
                exact_depth = depth.copy()
            else:
                exact_depth = self._renderer.render(self.T_world_cam(t_center_s)[0], want_depth=True)[1].copy()
        return RenderedFrame(image, t_center_s, plan.exposure_s, plan.gain, len(poses), speed, exact_depth)

    def release(self) -> None:
        self._renderer.release()

    def __enter__(self) -> "FrameSynthesizer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
