"""The local backend's bus side: services' roles, tenants' rules, and the settings that turn them on."""

from __future__ import annotations

import pytest

from arcoord.common import busacl
from arcoord.common.buspki import BusCA
from arcoord.common.errors import SettingsError
from arcoord.common.settings import load_settings
from arcoord.orchestrator.backends.base import StartError
from arcoord.orchestrator.backends.tenantbus import TenantBus, role_cn, tenant_acl
from arcoord.orchestrator.processes import PortAllocator
from arcoord.orchestrator.settings import OrchestratorSettings

SECRET = "0123456789abcdef0123456789abcdef-tenant"


def test_each_planned_service_has_the_common_name_its_rules_name():
    assert role_cn("lab", "a", "decoder") == busacl.decoder_cn("lab", "a") == "decoder.lab.a"
    assert role_cn("lab", "a", "engine:vio") == "engine.lab.a.vio"
    assert role_cn("lab", "a", "selector") == "selector.lab.a"
    assert role_cn("lab", "", "globalmap") == "globalmap.lab"
    with pytest.raises(StartError, match="no bus role"):
        role_cn("lab", "a", "detector")
    rules = tenant_acl("lab", "a", ["decoder", "engine:vio", "engine:orbslam3-mono", "selector"])
    assert {s["id"] for s in rules["subjects"]} == {
        "decoder.lab.a", "engine.lab.a.vio", "engine.lab.a.orbslam3-mono", "selector.lab.a", busacl.SHARED_ROUTER
    }  # fmt: skip
    assert {s["id"] for s in tenant_acl("lab", "", ["globalmap"])["subjects"]} == {"globalmap.lab", "router"}


def test_tls_and_tenant_routers_are_opt_in_and_checked_at_start(tmp_path):
    plain = load_settings(OrchestratorSettings, token_secret=SECRET)
    assert plain.bus_pki_dir is None and not plain.bus_tenant_routers and plain.bus.scheme == "tcp"
    env = TenantBus(plain, PortAllocator()).service_env("lab", "a", "decoder", tmp_path)
    assert env["ARCOORD_BUS__MODE"] == "peer" and env["ARCOORD_BUS__LISTEN"].startswith("tcp/")
    assert not any("TLS" in name for name in env)
    with pytest.raises(SettingsError, match="bus_pki_dir is for a bus on TLS"):
        load_settings(OrchestratorSettings, token_secret=SECRET, bus_pki_dir=tmp_path)
    with pytest.raises(SettingsError, match="needs ARCOORD_BUS_PKI_DIR"):
        load_settings(OrchestratorSettings, token_secret=SECRET, bus_tenant_routers=True)

    ca = BusCA.create()
    ca.save(tmp_path / "ca")
    own = ca.issue(tmp_path / "orchestrator", busacl.ORCHESTRATOR).bus_fields()
    settings = load_settings(
        OrchestratorSettings, token_secret=SECRET, bus={"connect": "tls/127.0.0.1:7447", **own},
        bus_pki_dir=tmp_path / "ca",
    )  # fmt: skip
    env = TenantBus(settings, PortAllocator()).service_env("lab", "a", "engine:vio", tmp_path / "a", "tls/h:1")
    assert env["ARCOORD_BUS__MODE"] == "client" and env["ARCOORD_BUS__CONNECT"] == "tls/h:1"
    assert env["ARCOORD_BUS__TLS_CERT"].endswith("engine.lab.a.vio.pem")
