"""Engines by name: the presets a device's registration (and ``ARCOORD_ENGINE``) can ask for.

A preset's name is also the engine's name on the bus (``keys.engine_pose(space, device, preset)``),
so one device can run several presets side by side. Factories import their engine lazily: only the
image of an engine installs its libraries (``pyorbslam3`` for ORB-SLAM3).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.errors import EngineError
from arcoord.engines.base import Engine

Factory = Callable[[str, DeviceCalibration, Path | None], Engine]


@dataclass(frozen=True)
class EnginePreset:
    name: str
    description: str
    factory: Factory  # (preset name, calibration, vocabulary path) -> Engine
    inertial: bool = False
    needs_vocabulary: bool = False
    package: str = ""  # the engine's package under arcoord.engines (its code: ``source_digest``)
    lazy_imports: tuple[str, ...] = ()  # modules its engine imports only when built (an idle pooled process warms them)


_PRESETS: dict[str, EnginePreset] = {}


def register(preset: EnginePreset) -> EnginePreset:
    if preset.name in _PRESETS:
        raise EngineError(f"engine preset {preset.name!r} is registered twice")
    _PRESETS[preset.name] = preset
    return preset


def presets() -> tuple[str, ...]:
    """The known preset names, sorted."""
    return tuple(sorted(_PRESETS))


def preset(name: str) -> EnginePreset:
    try:
        return _PRESETS[name]
    except KeyError:
        raise EngineError(f"unknown engine preset {name!r}; known: {', '.join(presets())}") from None


def build_engine(name: str, calibration: DeviceCalibration, vocabulary_path: str | Path | None = None) -> Engine:
    """The engine of preset ``name`` for a device with ``calibration``; ``EngineError`` if it cannot be built."""
    p = preset(name)
    if p.needs_vocabulary and vocabulary_path is None:
        raise EngineError(f"engine preset {name!r} needs a vocabulary (ARCOORD_VOCABULARY)")
    return p.factory(name, calibration, None if vocabulary_path is None else Path(vocabulary_path))


def _orbslam3(inertial: bool) -> Factory:
    def make(name: str, calibration: DeviceCalibration, vocabulary_path: Path | None) -> Engine:
        from arcoord.engines.orbslam3.engine import OrbSlam3Engine

        return OrbSlam3Engine(name, calibration, vocabulary_path, inertial=inertial)

    return make


register(
    EnginePreset("orbslam3-mono", "ORB-SLAM3, monocular (scale arbitrary)", _orbslam3(False), False, True, "orbslam3",
                 ("pyorbslam3",))
)
register(
    EnginePreset(
        "orbslam3-mono-inertial", "ORB-SLAM3, monocular-inertial (metric once the IMU initialises)",
        _orbslam3(True), True, True, "orbslam3", ("pyorbslam3",),
    )
)  # fmt: skip


def source_digest(name: str) -> str:
    """A digest of the code preset ``name`` runs (its package and the engine contract, tests left out):
    what an engine output cached offline is keyed by, so a changed engine is run again."""
    root = Path(__file__).resolve().parent
    files = [root / "base.py", root / "offline.py"]
    package = preset(name).package
    if package:
        files += sorted(p for p in (root / package).rglob("*.py") if "tests" not in p.relative_to(root).parts)
    h = hashlib.sha256(name.encode())
    for path in files:
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:12]


def _vio(name: str, calibration: DeviceCalibration, vocabulary_path: Path | None) -> Engine:
    from arcoord.engines.vio.engine import VioEngine

    return VioEngine(name, calibration)


register(EnginePreset("vio", "vio (ours, gtsam): KLT + IMU preintegration + iSAM2 fixed-lag smoother, metric",
                      _vio, inertial=True, needs_vocabulary=False, package="vio"))  # fmt: skip


def _direct(name: str, calibration: DeviceCalibration, vocabulary_path: Path | None) -> Engine:
    from arcoord.engines.direct.engine import DirectEngine

    return DirectEngine(name, calibration)


register(EnginePreset("direct", "direct (ours, experimental): photometric odometry on inverse-depth keyframes, "
                      "metric by the IMU", _direct, inertial=True, package="direct"))  # fmt: skip
