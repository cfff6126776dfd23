"""Engine presets by name, the engine settings, and the entry point's errors."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.datasets.euroc import CameraCalibration, ImuCalibration
from arcoord.common.errors import EngineError, SettingsError
from arcoord.common.settings import load_settings
from arcoord.engines.registry import build_engine, preset, presets
from arcoord.engines.settings import EngineSettings


@pytest.fixture
def calibration() -> DeviceCalibration:
    return DeviceCalibration(CameraCalibration(640, 480, 500.0, 500.0, 319.5, 239.5, rate_hz=30.0), ImuCalibration())


def test_the_orbslam3_presets_are_registered():
    assert {"orbslam3-mono", "orbslam3-mono-inertial"} <= set(presets())
    assert preset("orbslam3-mono-inertial").inertial and not preset("orbslam3-mono").inertial


def test_an_unknown_preset_names_the_known_ones(calibration):
    with pytest.raises(EngineError, match="unknown engine preset 'vins'.*orbslam3-mono, orbslam3-mono-inertial"):
        build_engine("vins", calibration)


def test_orbslam3_needs_a_readable_vocabulary(calibration, tmp_path):
    with pytest.raises(EngineError, match="needs a vocabulary"):
        build_engine("orbslam3-mono", calibration)
    with pytest.raises(EngineError, match="does not exist"):
        build_engine("orbslam3-mono", calibration, tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("not a vocabulary\n")
    with pytest.raises(EngineError, match="first line"):
        build_engine("orbslam3-mono-inertial", calibration, bad)


def test_engine_settings_come_from_the_environment(calibration, monkeypatch):
    monkeypatch.setenv("ARCOORD_SPACE", "lab")
    monkeypatch.setenv("ARCOORD_DEVICE", "phone1")
    monkeypatch.setenv("ARCOORD_ENGINE", "orbslam3-mono")
    monkeypatch.setenv("ARCOORD_CALIBRATION", calibration.to_json())
    monkeypatch.setenv("ARCOORD_VOCABULARY", "/data/voc.txt")
    settings = load_settings(EngineSettings)
    assert settings.engine == "orbslam3-mono" and str(settings.vocabulary) == "/data/voc.txt"
    monkeypatch.setenv("ARCOORD_VOCABULARY", "")
    assert load_settings(EngineSettings).vocabulary is None
    np.testing.assert_allclose(settings.device_calibration.camera.K, calibration.camera.K)
    monkeypatch.setenv("ARCOORD_CALIBRATION", '{"camera": {"width": 640}}')
    with pytest.raises(SettingsError, match="ARCOORD_CALIBRATION"):
        load_settings(EngineSettings)
    monkeypatch.delenv("ARCOORD_CALIBRATION")
    monkeypatch.setenv("ARCOORD_ENGINE", "a/b")
    with pytest.raises(SettingsError, match="ARCOORD_ENGINE.*ARCOORD_CALIBRATION|ARCOORD_CALIBRATION.*ARCOORD_ENGINE"):
        load_settings(EngineSettings)


def test_the_entry_point_turns_an_unknown_preset_into_one_line(calibration):
    env = {
        **os.environ, "ARCOORD_SPACE": "lab", "ARCOORD_DEVICE": "phone1", "ARCOORD_ENGINE": "nonesuch",
        "ARCOORD_CALIBRATION": calibration.to_json(), "ARCOORD_BUS__CONNECT": "tcp/127.0.0.1:9",
    }  # fmt: skip
    command = [sys.executable, "-m", "arcoord.engines"]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "arcoord.engines: error: unknown engine preset 'nonesuch'; "
        "known: direct, orbslam3-mono, orbslam3-mono-inertial, vio"
    ]


def test_source_digest_names_the_code_a_preset_runs():
    from arcoord.engines.registry import source_digest

    assert source_digest("vio") == source_digest("vio")  # stable
    digests = {name: source_digest(name) for name in ("vio", "direct", "orbslam3-mono", "orbslam3-mono-inertial")}
    assert len(set(digests.values())) == 4  # one per preset, also two presets of one package
    with pytest.raises(EngineError):
        source_digest("no-such-engine")
