"""Camera photometry: exposure integration (motion blur, rolling shutter), auto-exposure, lighting, noise.

Pure numpy/OpenCV; the renderer supplies radiance images at the sample times this module plans.
A frame integrates radiance over its exposure window. The window is sampled finely enough
that the image moves at most ``max_step_px`` between samples (as many samples as the motion
needs, not a fixed count). With a rolling shutter each row has its own window, so one set of
samples spanning all rows is rendered and each row averages the samples inside its window.
The frame is stamped at mid-exposure of the middle row.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from arcoord.common.errors import SynthesisError


@dataclass(frozen=True)
class LightingChange:
    """Room lighting scaled by ``gain`` over [start_s, start_s + duration_s], with linear ramps of ``ramp_s``.

    ``flicker_hz`` > 0 makes the change a flicker between 1 and ``gain`` at that frequency.
    """

    start_s: float
    duration_s: float
    gain: float
    ramp_s: float = 0.3
    flicker_hz: float = 0.0

    def factor(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, float)
        ramp = max(self.ramp_s, 1e-6)
        w = np.clip(np.minimum(t - self.start_s, self.start_s + self.duration_s - t) / ramp, 0.0, 1.0)
        if self.flicker_hz > 0:
            w = w * (0.5 + 0.5 * np.sign(np.sin(2 * np.pi * self.flicker_hz * (t - self.start_s))))
        return 1.0 + w * (self.gain - 1.0)


@dataclass(frozen=True)
class Photometry:
    """Switchable, parameterised camera effects; ``Photometry.ideal()`` turns every effect off."""

    motion_blur: bool = True
    exposure_s: float = 0.006  # initial (auto) or fixed exposure time
    auto_exposure: bool = True
    exposure_min_s: float = 0.0005
    exposure_max_s: float = 0.025
    max_gain: float = 4.0
    target_level: float = 0.42  # auto-exposure target: mean image level as a fraction of full scale
    ae_time_constant_s: float = 0.25
    rolling_shutter_s: float = 0.0  # readout time top to bottom row; 0 = global shutter
    noise: bool = True
    read_noise_dn: float = 1.2
    shot_noise_dn_per_e: float = 0.18  # DN per photo-electron at gain 1 (sets shot noise: var = k * signal)
    vignetting: float = 0.15  # relative fall-off at the image corners
    psf_sigma_px: float = 0.55  # lens blur, a Gaussian
    lighting: tuple[LightingChange, ...] = field(default_factory=tuple)
    max_step_px: float = 1.0  # image motion between exposure samples; the lens blur hides 1 px steps
    max_samples: int = 48

    @classmethod
    def ideal(cls) -> "Photometry":
        """No blur, fixed exposure, no noise, no vignetting or lens blur: for geometry tests."""
        return cls(motion_blur=False, auto_exposure=False, noise=False, vignetting=0.0, psf_sigma_px=0.0)

    def lighting_factor(self, t_s: np.ndarray) -> np.ndarray:
        f = np.ones_like(np.asarray(t_s, float))
        for change in self.lighting:
            f = f * change.factor(t_s)
        return f


# Radiance 0.6 at a 6 ms exposure and gain 1 reads as 0.45 of full scale.
SENSITIVITY_PER_S = 0.45 / (0.6 * 0.006)


@dataclass
class ExposurePlan:
    """Sample times of one frame and each image row's weights over them (rows, samples)."""

    t_center_s: float
    exposure_s: float
    gain: float
    sample_times_s: np.ndarray
    row_weights: np.ndarray  # (H, S), rows sum to 1; (1, S) when every row shares one window


def plan_exposure(
    t_center_s: float,
    exposure_s: float,
    gain: float,
    image_speed_px_s: float,
    height: int,
    photometry: Photometry,
) -> ExposurePlan:
    """Choose sample times for a frame so the image moves at most ``max_step_px`` between samples."""
    readout = photometry.rolling_shutter_s
    window = (exposure_s if photometry.motion_blur else 0.0) + readout
    n = 1
    if window > 0:
        n = int(np.ceil(image_speed_px_s * window / photometry.max_step_px)) + 1
        n = int(np.clip(n, 1 if not photometry.motion_blur and readout == 0 else 2, photometry.max_samples))
    if n == 1 or window == 0:
        return ExposurePlan(t_center_s, exposure_s, gain, np.array([t_center_s]), np.ones((1, 1)))
    step = window / n
    times = t_center_s - window / 2 + step * (np.arange(n) + 0.5)
    # Each sample stands for [t - step/2, t + step/2]; a row integrates its own exposure window.
    open_s = max(exposure_s if photometry.motion_blur else 0.0, step)
    if readout > 0:
        row_t = t_center_s + (np.arange(height) / max(height - 1, 1) - 0.5) * readout
    else:
        row_t = np.array([t_center_s])
    lo = np.maximum(times[None, :] - step / 2, row_t[:, None] - open_s / 2)
    hi = np.minimum(times[None, :] + step / 2, row_t[:, None] + open_s / 2)
    w = np.clip(hi - lo, 0.0, None)
    w /= w.sum(axis=1, keepdims=True)
    return ExposurePlan(t_center_s, exposure_s, gain, times, w)


def integrate(plan: ExposurePlan, radiances: list[np.ndarray]) -> np.ndarray:
    """Per-row weighted sum of the sample radiances (H, W) into one exposure-averaged radiance."""
    if len(radiances) != len(plan.sample_times_s):
        raise SynthesisError("one radiance image per planned sample is needed")
    if plan.row_weights.shape[0] == 1:
        acc = np.zeros_like(radiances[0])
        for wj, img in zip(plan.row_weights[0], radiances):
            acc += np.float32(wj) * img
        return acc
    acc = np.zeros_like(radiances[0])
    for j, img in enumerate(radiances):
        acc += plan.row_weights[:, j : j + 1].astype(np.float32) * img
    return acc


class AutoExposure:
    """A first-order exposure controller on the previous frame's mean level, then analog gain."""

    def __init__(self, photometry: Photometry):
        self.p = photometry
        self.exposure_s = photometry.exposure_s
        self.gain = 1.0

    def update(self, mean_level: float, dt_s: float) -> None:
        """Move exposure x gain toward the target after a frame whose mean level (0..1) was measured."""
        if not self.p.auto_exposure:
            return
        alpha = 1.0 - np.exp(-dt_s / self.p.ae_time_constant_s)
        ratio = (self.p.target_level / max(mean_level, 1e-3)) ** alpha
        total = np.clip(
            self.exposure_s * self.gain * ratio, self.p.exposure_min_s, self.p.exposure_max_s * self.p.max_gain
        )
        self.exposure_s = float(min(total, self.p.exposure_max_s))
        self.gain = float(max(total / self.exposure_s, 1.0))


class Sensor:
    """Turns exposure-averaged radiance into an 8-bit image: gain, vignetting, lens blur, noise, quantisation."""

    def __init__(self, photometry: Photometry, width: int, height: int, seed: int = 0):
        self.p = photometry
        self.rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        r2 = ((xx - (width - 1) / 2) ** 2 + (yy - (height - 1) / 2) ** 2) / (
            ((width - 1) / 2) ** 2 + ((height - 1) / 2) ** 2
        )
        self.vignette = (1.0 - photometry.vignetting * r2).astype(np.float32)

    def expose(self, radiance: np.ndarray, exposure_s: float, gain: float, lighting: float) -> np.ndarray:
        """The camera's uint8 image of an exposure-averaged radiance (H, W) under a lighting factor."""
        level = radiance * np.float32(SENSITIVITY_PER_S * exposure_s * gain * lighting)
        if self.p.vignetting:
            level = level * self.vignette
        if self.p.psf_sigma_px > 0:
            level = cv2.GaussianBlur(level, (0, 0), self.p.psf_sigma_px)
        dn = level * np.float32(255.0)
        if self.p.noise:
            k = self.p.shot_noise_dn_per_e * gain
            sigma = np.sqrt(np.maximum(dn, 0.0) * np.float32(k) + np.float32((self.p.read_noise_dn * gain) ** 2))
            dn = dn + sigma * self.rng.standard_normal(dn.shape, dtype=np.float32)
        return np.clip(np.rint(dn), 0, 255).astype(np.uint8)
