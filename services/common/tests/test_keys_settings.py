"""Key expressions and typed settings: identifiers cannot widen a subscription; bad settings name themselves."""

from __future__ import annotations

import secrets

import pytest

from arcoord.common import keys
from arcoord.common.errors import KeyExprError, SettingsError
from arcoord.common.settings import DeviceServiceSettings, check_secret, load_settings


def test_keys_follow_the_bus_contract():
    assert keys.frame("lab", "phone-1") == "arcoord/lab/phone-1/frame"
    assert keys.engine_pose("lab", "p", "orbslam3") == "arcoord/lab/p/pose/orbslam3"
    assert keys.selected_pose("lab", "p") == "arcoord/lab/p/pose"
    assert keys.alignment("lab", "p", "vio", 3) == "arcoord/lab/map/alignment/p/vio/3"
    assert keys.anchor("lab", "cup_1") == "arcoord/lab/map/anchors/cup_1"
    assert keys.parse_device_key("arcoord/lab/p/pose") == ("lab", "p", "pose")


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a*", "$x", "x?y", "a b", "é", "x" * 65])
def test_identifiers_that_could_widen_a_key_are_refused(bad):
    with pytest.raises(KeyExprError):
        keys.frame("lab", bad)
    with pytest.raises(KeyExprError):
        keys.frame(bad, "phone")


def test_parse_device_key_refuses_foreign_keys():
    with pytest.raises(KeyExprError):
        keys.parse_device_key("other/lab/p/pose")


def test_settings_come_from_the_environment_once(monkeypatch):
    monkeypatch.setenv("ARCOORD_SPACE", "lab")
    monkeypatch.setenv("ARCOORD_DEVICE", "phone1")
    monkeypatch.setenv("ARCOORD_GRPC_PORT", "50051")
    monkeypatch.setenv("ARCOORD_BUS__MODE", "peer")
    monkeypatch.setenv("ARCOORD_BUS__CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    settings = load_settings(DeviceServiceSettings)
    assert (settings.space, settings.device, settings.grpc_port) == ("lab", "phone1", 50051)
    assert settings.bus.mode == "peer"
    assert settings.bus.connect_endpoints == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert settings.bus.multicast_scouting is False


def test_missing_and_invalid_settings_name_their_variables(monkeypatch):
    monkeypatch.delenv("ARCOORD_SPACE", raising=False)
    monkeypatch.setenv("ARCOORD_DEVICE", "a/b")
    monkeypatch.setenv("ARCOORD_GRPC_PORT", "many")
    with pytest.raises(SettingsError) as info:
        load_settings(DeviceServiceSettings)
    message = str(info.value)
    assert "ARCOORD_SPACE" in message and "ARCOORD_DEVICE" in message and "ARCOORD_GRPC_PORT" in message


@pytest.mark.parametrize(
    "weak, why",
    [
        ("replace-me-with-openssl-rand-hex-32", "published placeholder"),  # .env.example's, 35 bytes
        ("Replace-Me-with-a-real-secret-0123456789", "published placeholder"),
        ("changeme-changeme-changeme-changeme", "published placeholder"),
        ("too-short-0123456789", "at least 32 bytes"),
        ("x" * 64, "distinct characters"),
    ],
)
def test_weak_and_published_secrets_are_refused(weak, why):
    with pytest.raises(ValueError, match=why):
        check_secret(weak)


def test_random_secrets_pass_the_strength_check():
    for _ in range(100):
        assert check_secret(secrets.token_hex(32)) and check_secret(secrets.token_urlsafe(32))
