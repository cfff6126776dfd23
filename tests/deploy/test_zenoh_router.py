"""deploy/zenoh/router.json5: a configuration Zenoh itself accepts, for a router clients reach by name only."""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

ROUTER = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "router.json5"


def setting(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


def test_router_config_parses_with_zenoh():
    config = zenoh.Config.from_file(str(ROUTER))
    assert setting(config, "mode") == "router"
    assert setting(config, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert setting(config, "scouting/multicast/enabled") is False
    assert setting(config, "scouting/gossip/enabled") is False
    assert setting(config, "adminspace/permissions") == {"read": True, "write": False}
    # the health check's endpoint, on loopback only: the REST plugin accepts PUTs onto the bus
    assert setting(config, "plugins/rest/http_port") == "127.0.0.1:8000"


def test_services_default_to_this_router_port():
    from arcoord.common.settings import BusSettings

    config = zenoh.Config.from_file(str(ROUTER))
    port = setting(config, "listen/endpoints")[0].rsplit(":", 1)[1]
    assert BusSettings().connect_endpoints == [f"tcp/127.0.0.1:{port}"]
    assert BusSettings().multicast_scouting is False
