"""Prometheus files: promtool accepts the configurations and rules and passes the alert unit tests; every metric the
alerts use is one a service defines."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
PROMETHEUS = REPO / "deploy" / "prometheus"


def test_compose_config_is_valid(promtool, deploy):
    result = deploy.run([promtool, "check", "config", PROMETHEUS / "prometheus.yml"])
    assert result.returncode == 0, result.stdout + result.stderr


def test_kubernetes_config_is_valid(promtool, deploy, tmp_path):
    result = deploy.run([promtool, "check", "config", PROMETHEUS / "kubernetes.yml"])
    output = result.stdout + result.stderr
    if result.returncode and "field kubernetes_sd_configs not found" in output:
        # Debian builds Prometheus without Kubernetes service discovery, so its promtool cannot parse that
        # block: check everything else (jobs, relabelling, rule files) with static targets in its place.
        config = yaml.safe_load((PROMETHEUS / "kubernetes.yml").read_text())
        for job in config["scrape_configs"]:
            assert job.pop("kubernetes_sd_configs"), job["job_name"]
            job["static_configs"] = [{"targets": ["127.0.0.1:9100"]}]
        for i, rule_file in enumerate(config.get("rule_files", [])):
            config["rule_files"][i] = str((PROMETHEUS / rule_file).resolve())
        static = tmp_path / "kubernetes-static.yml"
        static.write_text(yaml.safe_dump(config))
        result = deploy.run([promtool, "check", "config", static])
        output = result.stdout + result.stderr
    assert result.returncode == 0, output


def test_alert_rules_are_valid(promtool, deploy):
    result = deploy.run([promtool, "check", "rules", PROMETHEUS / "alerts.yml"])
    assert result.returncode == 0, result.stdout + result.stderr


def test_alert_unit_tests_pass(promtool, deploy):
    result = deploy.run([promtool, "test", "rules", PROMETHEUS / "alerts_test.yml"])
    assert result.returncode == 0, result.stdout + result.stderr


def defined_metrics() -> set[str]:
    """Series names the services' prometheus_client metrics expose (``_total``, ``_bucket`` ... included)."""
    suffixes = {
        "Counter": ("_total", "_created"),
        "Gauge": ("",),
        "Histogram": ("_bucket", "_sum", "_count", "_created"),
        "Summary": ("", "_sum", "_count", "_created"),
    }
    names: set[str] = set()
    pattern = re.compile(r"\b(Counter|Gauge|Histogram|Summary)\(\s*\"(arcoord_\w+)\"")
    for path in (REPO / "services").rglob("*.py"):
        if "tests" in path.parts:
            continue
        for kind, name in pattern.findall(path.read_text()):
            base = name.removesuffix("_total") if kind == "Counter" else name
            names.update(base + suffix for suffix in suffixes[kind])
    return names


def test_alerts_use_metrics_the_services_define():
    rules = yaml.safe_load((PROMETHEUS / "alerts.yml").read_text())
    used = {
        name for group in rules["groups"] for rule in group["rules"]
        for name in re.findall(r"\barcoord_\w+", rule["expr"])
    }
    assert used, "no arcoord metrics in alerts.yml"
    missing = sorted(used - defined_metrics())
    assert not missing, f"alerts.yml uses metrics no service defines (yet): {missing}"
