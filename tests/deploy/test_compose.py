"""docker-compose.yml: valid for the compose CLI with .env.example, consistent with the Dockerfiles, the services'
settings, the Zenoh router and the Prometheus scrape targets."""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
PIPELINE = ("decoder", "engine-orbslam3", "engine-vio", "selector")
ENGINES = ("engine-vio", "engine-orbslam3")  # the static pipeline's engine services, in the selector's preference
# Experimental engine services outside the pipeline, each under a compose profile of its own: `docker compose up`
# leaves them out, `--profile <profile>` adds them beside the pipeline (nothing selects their poses).
OPTIONAL_ENGINES = {"engine-direct": "direct"}
# Compose service -> the settings class its process reads (every ARCOORD_* variable given must be a field).
SETTINGS = {
    "gateway": "arcoord.gateway.settings:GatewaySettings",
    "orchestrator": "arcoord.orchestrator.settings:OrchestratorSettings",
    "decoder": "arcoord.decoder.settings:DecoderSettings",
    "engine-orbslam3": "arcoord.engines.settings:EngineSettings",
    "engine-vio": "arcoord.engines.settings:EngineSettings",
    "engine-direct": "arcoord.engines.settings:EngineSettings",
    "selector": "arcoord.selector.settings:SelectorSettings",
    "globalmap": "arcoord.globalmap.settings:GlobalMapSettings",
}


def test_compose_config_is_valid(compose_bin, deploy, clean_env):
    for profile in ([], ["--profile", "sim"], ["--profile", "direct"], ["--profile", "sim", "--profile", "direct"]):
        result = deploy.run([compose_bin, "--env-file", ".env.example", *profile, "config", "-q"], env=clean_env)
        assert result.returncode == 0, result.stderr


def test_compose_refuses_to_start_without_the_secrets(compose_bin, deploy, clean_env, tmp_path):
    """Without an env file the required variables are named, not silently empty."""
    empty = tmp_path / "empty.env"
    empty.write_text("")
    result = deploy.run([compose_bin, "--env-file", empty, "config", "-q"], env=clean_env)
    assert result.returncode != 0
    for variable in ("ARCOORD_TOKEN_SECRET", "ARCOORD_ADMIN_TOKEN", "ARCOORD_CALIBRATION"):
        assert variable in result.stderr


def test_every_built_service_has_its_dockerfile(compose_config, deploy):
    built = {}
    for name, service in compose_config["services"].items():
        if "build" in service:
            assert Path(service["build"]["context"]).resolve() == REPO, f"{name}: build context is not the repo"
            built[name] = Path(service["build"]["dockerfile"])
            assert (REPO / built[name]).is_file(), f"{name}: {built[name]} missing"
    assert built == deploy.IMAGES, "compose builds exactly the images arcoord has (one Dockerfile each)"


def test_every_image_builds_on_the_base_compose_builds_first(compose_config, compose_bin, deploy, clean_env):
    """The build-only service `base` builds deploy/base.Dockerfile, tagged like the other images; each built service
    names its image as the context its Dockerfile's FROM ${BASE_IMAGE} resolves to (service:base), which makes compose
    build base first. base's profile is one no run enables (`docker compose up` starts no container of it): compose
    enables it for the builds that need it."""
    result = deploy.run([compose_bin, "--env-file", ".env.example", *deploy_profiles(), "--profile", "base", "config",
                         "--format", "json"], env=clean_env)  # fmt: skip
    assert result.returncode == 0, result.stderr
    services = json.loads(result.stdout)["services"]
    base = services["base"]
    assert Path(base["build"]["context"]).resolve() == REPO and base["build"]["dockerfile"] == "deploy/base.Dockerfile"
    assert {k for k, v in base.items() if v} <= {"build", "image", "profiles", "networks"}, "build only: nothing to run"
    assert base["profiles"] == ["base"] and "base" not in deploy.COMPOSE_PROFILES
    assert "base" not in compose_config["services"], "a run with the usual profiles starts no base container"
    app_version = yaml.safe_load((REPO / "helm/arcoord/Chart.yaml").read_text())["appVersion"]
    assert base["image"] == f"arcoord/base:{app_version}", "the tag `make images` gives it"
    built = {name: service for name, service in compose_config["services"].items() if "build" in service}
    assert built
    for name, service in built.items():
        assert service["image"].rpartition("/")[0] == base["image"].rpartition("/")[0], name  # same registry, tag
        assert service["image"].rpartition(":")[2] == base["image"].rpartition(":")[2], name
        context = service["build"].get("args", {}).get("BASE_IMAGE")
        assert context and service["build"].get("additional_contexts", {}).get(context) == "service:base", (
            f"{name}: BASE_IMAGE names no additional context of the image of base")
        dockerfile = deploy.parse_dockerfile(Path(service["build"]["dockerfile"]))
        assert dockerfile.own(dockerfile.final)[0].base == "${BASE_IMAGE}", f"{name}: not FROM ${{BASE_IMAGE}}"


def test_healthchecks_and_start_order(compose_config):
    services = compose_config["services"]
    for name, service in services.items():
        if name != "device":
            assert service.get("healthcheck", {}).get("test"), f"{name} has no healthcheck"
        for dependency, how in service.get("depends_on", {}).items():
            assert how["condition"] == "service_healthy", f"{name} -> {dependency}: {how}"
            assert services[dependency].get("healthcheck"), f"{name} waits for {dependency}, which has no check"
    assert set(services["orchestrator"]["depends_on"]) >= {"gateway", *PIPELINE}
    for name in ("gateway", *PIPELINE, *OPTIONAL_ENGINES):
        assert "zenoh" in services[name]["depends_on"]
    for name, service in services.items():  # `docker compose up` without the profile must not need them
        assert not set(service.get("depends_on", {})) & set(OPTIONAL_ENGINES), name


def test_everything_joins_the_compose_router(compose_config, repo):
    import zenoh

    listen = json.loads(zenoh.Config.from_file(str(repo / "deploy/zenoh/router.json5")).get_json("listen/endpoints"))
    port = listen[0].rsplit(":", 1)[1]
    for name, service in compose_config["services"].items():
        env = service.get("environment", {})
        if name in SETTINGS:
            assert env.get("ARCOORD_BUS__CONNECT") == f"tcp/zenoh:{port}", name
            assert env.get("ARCOORD_BUS__MODE") == "client", name


def test_zenoh_router_image_matches_the_python_binding(compose_config, deploy):
    image = compose_config["services"]["zenoh"]["image"]
    assert image == f"eclipse/zenoh:{deploy.pins(REPO / 'requirements.txt')['eclipse-zenoh']}"


SECRETS = ("ARCOORD_TOKEN_SECRET", "ARCOORD_ADMIN_TOKEN")  # .env.example's placeholders, to replace


def _service_environment(service: str, compose_config: dict, monkeypatch) -> tuple[type, dict]:
    """The service's settings class, and its compose environment set as the only ARCOORD_* variables."""
    import importlib

    module, cls_name = SETTINGS[service].split(":")
    try:
        cls = getattr(importlib.import_module(module), cls_name)
    except ModuleNotFoundError as exc:
        pytest.fail(f"{service}: {module} does not exist (yet): {exc}")
    env = compose_config["services"][service]["environment"]
    for key in list(os.environ):
        if key.startswith("ARCOORD_"):
            monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    return cls, env


@pytest.mark.parametrize("service", sorted(SETTINGS))
def test_environment_builds_the_services_settings(service, compose_config, monkeypatch):
    """The service's settings class accepts the compose environment (plus the image's ENV) and uses all of it,
    once the secrets are replaced as .env.example says."""
    from arcoord.common.settings import load_settings

    cls, env = _service_environment(service, compose_config, monkeypatch)
    cls_name = cls.__name__
    for key in SECRETS:
        if key in env:
            monkeypatch.setenv(key, secrets.token_hex(32))
    settings = load_settings(cls)
    unknown = sorted(
        key for key in env if key.startswith("ARCOORD_")
        and key[len("ARCOORD_"):].lower().split("__")[0] not in cls.model_fields
    )
    assert not unknown, f"{service}: {cls_name} has no field for {', '.join(unknown)} (ignored silently)"
    for name in ("space", "device"):  # per-device services have both, the per-space global map a space only
        if name in cls.model_fields:
            assert getattr(settings, name) == env[f"ARCOORD_{name.upper()}"], name


@pytest.mark.parametrize("service, variables", [("gateway", SECRETS[:1]), ("orchestrator", SECRETS)])
def test_the_published_placeholder_secrets_refuse_to_start(service, variables, compose_config, monkeypatch):
    """With .env.example's secrets left as they ship (anyone could forge tokens), each service that reads one
    refuses to start and names the variable."""
    from arcoord.common.errors import SettingsError
    from arcoord.common.settings import load_settings

    cls, env = _service_environment(service, compose_config, monkeypatch)
    with pytest.raises(SettingsError) as refused:
        load_settings(cls)
    for variable in variables:
        assert env[variable] == "replace-me-with-openssl-rand-hex-32"  # still the placeholder .env.example ships
        assert f"{variable}: Value error, is a published placeholder" in str(refused.value)


def test_static_pipeline_addresses_match_the_services(compose_config):
    """The orchestrator's static backend is told where the pipeline's gRPC servers are: the ports they listen on."""
    services = compose_config["services"]
    orchestrator = services["orchestrator"]["environment"]
    assert orchestrator["ARCOORD_BACKEND"] == "static"
    assert orchestrator["ARCOORD_STATIC_DEVICE"] == (
        f"{services['decoder']['environment']['ARCOORD_SPACE']}/{services['decoder']['environment']['ARCOORD_DEVICE']}"
    )
    engines = [services[name]["environment"]["ARCOORD_ENGINE"] for name in ENGINES]
    assert engines == ["vio", "orbslam3-mono-inertial"]
    addresses = dict(item.split("=", 1) for item in orchestrator["ARCOORD_STATIC_SERVICES"].split(","))
    assert addresses == {
        "decoder": f"decoder:{services['decoder']['environment']['ARCOORD_GRPC_PORT']}",
        **{
            f"engine:{services[name]['environment']['ARCOORD_ENGINE']}":
                f"{name}:{services[name]['environment']['ARCOORD_GRPC_PORT']}"
            for name in ENGINES
        },
        "selector": f"selector:{services['selector']['environment']['ARCOORD_GRPC_PORT']}",
    }
    assert services["selector"]["environment"]["ARCOORD_ENGINES"] == ",".join(engines), "vio preferred"
    for name in PIPELINE:
        env = services[name]["environment"]
        assert (env["ARCOORD_SPACE"], env["ARCOORD_DEVICE"]) == tuple(orchestrator["ARCOORD_STATIC_DEVICE"].split("/"))


def test_engines_have_their_own_ports(compose_config):
    """The engine images all default to 7810 / 9110: on the one compose network each engine needs its own (the
    optional ones too, as they run beside the pipeline's)."""
    services = compose_config["services"]
    ports = [services[name]["environment"][key] for name in (*ENGINES, *OPTIONAL_ENGINES)
             for key in ("ARCOORD_GRPC_PORT", "ARCOORD_METRICS_PORT")]
    assert len(ports) == len(set(ports)), ports
    for name in ("engine-vio", "engine-direct"):  # vio and direct need none
        assert "ARCOORD_VOCABULARY" not in services[name]["environment"], name


def test_the_direct_engine_is_in_its_profile_only(compose_config, compose_bin, deploy, clean_env):
    """engine-direct runs with `--profile direct` and not with a plain `docker compose up`; it is engine 2 of the
    compose network's port plan (7810+i / 9110+i) and outside the pipeline: neither the selector, the static
    backend nor the registration name it."""

    def services_of(*profiles: str) -> set[str]:
        args = [a for p in profiles for a in ("--profile", p)]
        result = deploy.run([compose_bin, "--env-file", ".env.example", *args, "config", "--services"], env=clean_env)
        assert result.returncode == 0, result.stderr
        return set(result.stdout.split())

    assert set(deploy.COMPOSE_PROFILES) >= set(OPTIONAL_ENGINES.values()), "compose_config resolves every profile"
    default = services_of()
    for name, profile in OPTIONAL_ENGINES.items():
        assert compose_config["services"][name]["profiles"] == [profile], name
        assert name not in default, f"`docker compose up` starts {name}"
        assert services_of(profile) == default | {name}, f"--profile {profile} adds exactly {name}"
    assert services_of("sim", "direct") == default | {"device", *OPTIONAL_ENGINES}
    services = compose_config["services"]
    env = services["engine-direct"]["environment"]
    assert env["ARCOORD_ENGINE"] == "direct"
    assert (env["ARCOORD_GRPC_PORT"], env["ARCOORD_METRICS_PORT"]) == ("7812", "9112")
    orchestrator = services["orchestrator"]["environment"]
    assert "direct" not in services["selector"]["environment"]["ARCOORD_ENGINES"].split(",")
    assert "direct" not in orchestrator["ARCOORD_DEFAULT_ENGINES"].split(",")
    assert "engine-direct" not in orchestrator["ARCOORD_STATIC_SERVICES"]


def test_the_static_backend_admits_the_device_with_its_default_engines(compose_config, monkeypatch):
    """A registration naming no engines (ARCOORD_DEFAULT_ENGINES), and the simulator's --engines, ask for exactly
    the engines the static pipeline runs: the static backend admits them (it then waits for the services, which
    do not run here: StartError), where other engines are refused (NotServedError)."""
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.common.settings import load_settings
    from arcoord.orchestrator.backends.base import DeviceSpec, NotServedError, StartError, VideoSpec, engines_of
    from arcoord.orchestrator.backends.static import StaticBackend
    from arcoord.orchestrator.settings import OrchestratorSettings

    services = compose_config["services"]
    _service_environment("orchestrator", compose_config, monkeypatch)
    for key in SECRETS:
        monkeypatch.setenv(key, secrets.token_hex(32))
    settings = load_settings(OrchestratorSettings).model_copy(update={"start_timeout_s": 0.2})
    default = settings.default_engines
    assert engines_of(default) == tuple(services["selector"]["environment"]["ARCOORD_ENGINES"].split(","))
    simulated = [a.split("=", 1)[1] for a in services["device"]["command"] if a.startswith("--engines=")]
    assert simulated == [default]

    calibration = DeviceCalibration.from_json(services["decoder"]["environment"]["ARCOORD_CALIBRATION"])
    space, device = settings.static_device.split("/")

    def spec(preset: str) -> DeviceSpec:
        video = VideoSpec(int(calibration.camera.width), int(calibration.camera.height), calibration.camera.rate_hz)
        return DeviceSpec(space, device, calibration, video, preset)

    backend = StaticBackend(settings)
    try:
        assert sorted(backend.engines) == sorted(engines_of(default))
        with pytest.raises(StartError):  # admitted: waits for services that do not run here
            backend.start_device(spec(default))
        for other in ("orbslam3-mono-inertial", "vio", "direct", "vio,direct", "none"):
            with pytest.raises(NotServedError):
                backend.start_device(spec(other))
    finally:
        backend.close()


def test_calibration_example_is_a_device_calibration(compose_config):
    from arcoord.common.calibration import DeviceCalibration

    services = compose_config["services"]
    calibration = DeviceCalibration.from_json(services["engine-orbslam3"]["environment"]["ARCOORD_CALIBRATION"])
    assert (calibration.camera.width, calibration.camera.height) == (640, 480)
    # Every service of the pipeline that reads a calibration gets the device's (the selector: its T_body_cam).
    for name in ("decoder", *ENGINES, *OPTIONAL_ENGINES, "selector"):
        assert services[name]["environment"].get("ARCOORD_CALIBRATION") == (
            services["engine-orbslam3"]["environment"]["ARCOORD_CALIBRATION"]
        ), name


def test_prometheus_scrapes_every_service_where_it_serves_metrics(compose_config, repo):
    """Each target is a compose service's metrics port; each service with metrics is a target. The services of a
    profile are found by DNS (a target only while they run), the others listed."""
    config = yaml.safe_load((repo / "deploy/prometheus/prometheus.yml").read_text())
    jobs = [job for job in config["scrape_configs"] if job["job_name"].startswith("arcoord-")]
    targets = {
        target: job.get("metrics_path", "/metrics")
        for job in jobs for static in job.get("static_configs", []) for target in static["targets"]
    }
    discovered = {
        f"{name}:{dns['port']}": job.get("metrics_path", "/metrics")
        for job in jobs for dns in job.get("dns_sd_configs", []) for name in dns["names"]
    }
    assert not targets.keys() & discovered.keys(), "listed and discovered"
    services = compose_config["services"]
    for target in targets:  # listed: always running; found by DNS: in a profile
        assert "profiles" not in services[target.rpartition(":")[0]], f"{target}: in a profile, find it by DNS"
    for target in discovered:
        assert "profiles" in services[target.rpartition(":")[0]], f"{target}: always running, list it"
    targets |= discovered
    expected = {}
    for name, service in compose_config["services"].items():
        env = service.get("environment", {})
        if "ARCOORD_METRICS_PORT" in env:
            expected[f"{name}:{env['ARCOORD_METRICS_PORT']}"] = "/metrics"
        elif name == "orchestrator":  # /metrics on its API port
            expected[f"{name}:{env['ARCOORD_API_PORT']}"] = "/metrics"
    assert targets == expected
    mounted = {v["source"]: v["target"] for v in compose_config["services"]["prometheus"]["volumes"]}
    assert mounted[str(repo / "deploy/prometheus/prometheus.yml")] == "/etc/prometheus/prometheus.yml"
    for rule_file in config["rule_files"]:
        assert mounted[str(repo / "deploy/prometheus" / rule_file)] == f"/etc/prometheus/{rule_file}"


def test_published_ports(compose_config):
    """Devices reach the gateway (UDP + TCP) and the orchestrator; Zenoh only from this host; metrics not at all."""
    published = {
        (name, int(p["target"]), p["protocol"]): p.get("host_ip", "")
        for name, service in compose_config["services"].items() for p in service.get("ports", [])
    }
    gateway = compose_config["services"]["gateway"]["environment"]
    assert published[("gateway", int(gateway["ARCOORD_UDP_PORT"]), "udp")] == ""
    assert published[("gateway", int(gateway["ARCOORD_HTTP_PORT"]), "tcp")] == ""
    assert published[("zenoh", 7447, "tcp")] == "127.0.0.1"
    per_device = (*PIPELINE, *OPTIONAL_ENGINES)
    assert not any(name in per_device for name, _, _ in published), "per-device services are not published"
    assert ("gateway", int(gateway["ARCOORD_METRICS_PORT"]), "tcp") not in published


def test_third_party_images_are_pinned(compose_config):
    for name, service in compose_config["services"].items():
        if "build" not in service:
            repository, _, tag = service["image"].rpartition(":")
            assert repository and tag and tag != "latest", f"{name}: image {service['image']} has no pinned tag"


def test_image_names_match_the_helm_chart(compose_config):
    """compose tags what it builds as the chart's default repositories (arcoord/<image>), at the chart's version."""
    chart = yaml.safe_load((REPO / "helm/arcoord/values.yaml").read_text())
    app_version = yaml.safe_load((REPO / "helm/arcoord/Chart.yaml").read_text())["appVersion"]
    repositories = {
        "gateway": chart["gateway"]["image"]["repository"],
        "orchestrator": chart["orchestrator"]["image"]["repository"],
        "decoder": chart["pipeline"]["decoder"]["image"]["repository"],
        "selector": chart["pipeline"]["selector"]["image"]["repository"],
        "globalmap": chart["globalmap"]["image"]["repository"],
    }
    # The chart's engines by image: compose's engine service of that image runs one of the chart's presets of it.
    chart_engines: dict[str, set[str]] = {}
    for engine in chart["pipeline"]["engines"]:
        repository = engine["image"]["repository"]
        repositories[repository.rpartition("/")[2]] = repository
        chart_engines.setdefault(repository.rpartition("/")[2], set()).add(engine["name"])
    assert set(chart_engines) == {*ENGINES, *OPTIONAL_ENGINES}, "compose and the chart run the same engine images"
    for name in (*ENGINES, *OPTIONAL_ENGINES):
        assert compose_config["services"][name]["environment"]["ARCOORD_ENGINE"] in chart_engines[name], name
    for name, repository in repositories.items():
        assert compose_config["services"][name]["image"] == f"{repository}:{app_version}", name


def test_a_certificate_folder_turns_tls_on_at_the_edges(compose_bin, deploy, clean_env, tmp_path, monkeypatch):
    """ARCOORD_TLS_DIR set: the gateway and the orchestrator get its certificate (mounted read-only) and serve TLS
    with it, the orchestrator tells devices wss://, the simulator registers over https:// and verifies by ca.crt."""
    import importlib

    from arcoord.common.settings import load_settings
    from arcoord.common.testpki import make_pki

    pki = make_pki(tmp_path / "tls")
    env_file = tmp_path / "tls.env"
    env_file.write_text((REPO / ".env.example").read_text().replace("\nARCOORD_TLS_DIR=\n",
                                                                    f"\nARCOORD_TLS_DIR={tmp_path / 'tls'}\n"))
    result = deploy.run([compose_bin, "--env-file", env_file, "--profile", "sim", "config", "--format", "json"],
                        env=clean_env)  # fmt: skip
    assert result.returncode == 0, result.stderr
    services = json.loads(result.stdout)["services"]
    mounted = "/run/arcoord/tls"
    for name in ("gateway", "orchestrator", "device"):
        (mount,) = [v for v in services[name]["volumes"] if v["target"] == mounted]
        assert Path(mount["source"]) == tmp_path / "tls" and mount["read_only"], name
    assert services["device"]["environment"]["ARCOORD_CA_FILE"] == f"{mounted}/ca.crt"
    assert "--api=https://127.0.0.1:7700" in services["device"]["command"]
    for name in ("gateway", "orchestrator"):
        module, cls = SETTINGS[name].split(":")
        for key in list(os.environ):
            if key.startswith("ARCOORD_"):
                monkeypatch.delenv(key)
        for key, value in services[name]["environment"].items():  # the container's paths, here in tmp_path
            monkeypatch.setenv(key, value.replace(mounted, str(tmp_path / "tls")))
        for key in SECRETS:
            monkeypatch.setenv(key, secrets.token_hex(32))
        settings = load_settings(getattr(importlib.import_module(module), cls))
        assert settings.tls and settings.tls_cert == pki.cert_file and settings.tls_key == pki.key_file, name
    assert settings.gateway_ws_url.startswith("wss://")
    # without the folder, plain: nothing of TLS is set
    plain = json.loads(deploy.run([compose_bin, "--env-file", ".env.example", "--profile", "sim", "config", "--format",
                                   "json"], env=clean_env).stdout)["services"]  # fmt: skip
    assert not plain["gateway"]["environment"]["ARCOORD_TLS_CERT"]
    assert not plain["device"]["environment"]["ARCOORD_CA_FILE"]
    assert plain["orchestrator"]["environment"]["ARCOORD_GATEWAY_WS_URL"].startswith("ws://")


# ---------------------------------------------------------------------------------- the authenticated bus override


@pytest.fixture(scope="module")
def bus_pki(tmp_path_factory) -> Path:
    """What ``arcoord bus-pki`` writes for compose's defaults."""
    from arcoord.cli import bus_pki

    out = tmp_path_factory.mktemp("bus-pki")
    bus_pki.write(out, "demo", "phone1", ["vio", "orbslam3-mono-inertial", "direct"])
    return out


@pytest.fixture(scope="module")
def bus_tls_config(compose_bin, deploy, clean_env, bus_pki) -> dict:
    result = deploy.run([compose_bin, "-f", "docker-compose.yml", "-f", "deploy/bus-tls.compose.yml", "--env-file",
                         ".env.example", *deploy_profiles(), "config", "--format", "json"],
                        env=clean_env | {"ARCOORD_BUS_PKI": str(bus_pki)})  # fmt: skip
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def deploy_profiles() -> list[str]:
    return [arg for profile in ("sim", "direct") for arg in ("--profile", profile)]


def _expected_common_name(env: dict) -> str:
    from arcoord.common import busacl

    role = env["ARCOORD_SERVICE_ROLE"]
    return {"gateway": busacl.GATEWAY, "orchestrator": busacl.ORCHESTRATOR}.get(role) or {
        "globalmap": lambda: busacl.globalmap_cn(env["ARCOORD_SPACE"]),
        "decoder": lambda: busacl.decoder_cn(env["ARCOORD_SPACE"], env["ARCOORD_DEVICE"]),
        "selector": lambda: busacl.selector_cn(env["ARCOORD_SPACE"], env["ARCOORD_DEVICE"]),
        "engine": lambda: busacl.engine_cn(env["ARCOORD_SPACE"], env["ARCOORD_DEVICE"], env["ARCOORD_ENGINE"]),
    }[role]()


def test_the_bus_tls_override_gives_each_service_its_own_certificate_only(bus_tls_config, bus_pki, monkeypatch):
    """Every service on the bus connects over TLS with a certificate whose common name is its role (the one the
    router's rules name) and whose names hold its compose host; it mounts that key and no other; its settings
    build with those files."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    from arcoord.common.settings import load_settings

    services = bus_tls_config["services"]
    on_bus = [n for n, s in services.items() if "ARCOORD_BUS__CONNECT" in (s.get("environment") or {})]
    assert set(on_bus) == set(SETTINGS)
    for name in on_bus:
        env = dict(services[name]["environment"])
        assert env["ARCOORD_BUS__CONNECT"] == "tls/zenoh:7447", name
        mounts = {v["target"]: Path(v["source"]) for v in services[name].get("volumes", []) if v["type"] == "bind"}
        keys_mounted = [t for t, s in mounts.items() if s.parent == bus_pki and s.suffix == ".key"]
        assert keys_mounted == [env["ARCOORD_BUS__TLS_KEY"]], name  # its own key, and no other
        env["ARCOORD_SERVICE_ROLE"] = "engine" if name.startswith("engine-") else name
        cert = x509.load_pem_x509_certificate(mounts[env["ARCOORD_BUS__TLS_CERT"]].read_bytes())
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == _expected_common_name(env), name
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(
            x509.DNSName)
        assert name in names, (name, names)
        # the settings accept the files (checked to exist) as the container sees them
        module, cls_name = SETTINGS[name].split(":")
        import importlib

        cls = getattr(importlib.import_module(module), cls_name)
        for key in list(os.environ):
            if key.startswith("ARCOORD_"):
                monkeypatch.delenv(key)
        for key, value in env.items():
            if key.startswith("ARCOORD_") and key != "ARCOORD_SERVICE_ROLE":
                monkeypatch.setenv(key, str(mounts.get(value, value)))
        for key in SECRETS:
            if key in env:
                monkeypatch.setenv(key, secrets.token_hex(32))
        settings = load_settings(cls)
        assert settings.bus.tls and settings.bus.scheme == "tls", name
    router = services["zenoh"]
    assert router["command"] == ["-c", "/run/arcoord/bus/router.json5"]


def test_the_generated_router_config_serves_the_pipeline_over_tls_with_its_rules(bus_pki, tmp_path):
    """The router of ``router.json5`` (paths moved from the container's mount to the folder): the gateway's video
    reaches the decoder; an engine's certificate cannot read it (``test_busacl`` tries every other operation on
    the same rules)."""
    import time

    import zenoh

    from arcoord.cli.bus_pki import MOUNT
    from arcoord.common import keys
    from arcoord.common.bus import client_settings, open_session
    from arcoord.common.net import free_port

    port = free_port()
    text = (bus_pki / "router.json5").read_text().replace(MOUNT, str(bus_pki))
    config = json.loads(text)
    config["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    config["plugins"] = {}  # no REST plugin in the Python router
    path = tmp_path / "router.json5"
    path.write_text(json.dumps(config))
    router = zenoh.open(zenoh.Config.from_file(str(path)))
    try:
        def identity(cn):
            return {"tls_ca": str(bus_pki / "ca.pem"), "tls_cert": str(bus_pki / f"{cn}.pem"),
                    "tls_key": str(bus_pki / f"{cn}.key")}  # fmt: skip

        endpoint = f"tls/localhost:{port}"
        got: dict[str, list] = {"decoder": [], "engine": []}
        with (
            open_session(client_settings(endpoint, **identity("gateway"))) as gateway,
            open_session(client_settings(endpoint, **identity("decoder.demo.phone1"))) as decoder,
            open_session(client_settings(endpoint, **identity("engine.demo.phone1.vio"))) as engine,
        ):  # fmt: skip
            video = keys.video("demo", "phone1")
            decoder.declare_subscriber(video, lambda s: got["decoder"].append(s))
            engine.declare_subscriber(video, lambda s: got["engine"].append(s))
            time.sleep(1.0)
            for _ in range(3):
                gateway.put(video, b"frame")
            deadline = time.monotonic() + 5.0
            while len(got["decoder"]) < 3 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert len(got["decoder"]) == 3 and got["engine"] == []
    finally:
        router.close()
