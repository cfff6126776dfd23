"""Every image's Dockerfile: hadolint-clean, parseable, building from files that exist and reach the build context,
running the service's entry point as a non-root user, stating its licence."""

from __future__ import annotations

import importlib.metadata as md
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
IMAGES = [
    "gateway", "decoder", "engine-orbslam3", "engine-vio", "engine-direct", "selector", "globalmap", "orchestrator",
    "device",
]
BASE_IMAGE = "python:3.11-slim-bookworm"  # python:3.11-slim pinned to Debian 12, the release CI runs on
GPL_IMAGE = "engine-orbslam3"


def test_every_image_is_checked(deploy):
    assert sorted(IMAGES) == sorted(deploy.IMAGES), "the parametrised checks below cover every image arcoord builds"


def test_hadolint_passes_every_dockerfile(hadolint, deploy):
    """hadolint with the repository's .hadolint.yaml; any finding (infos too) fails."""
    paths = [str(p) for p in deploy.IMAGES.values()]
    result = deploy.run([hadolint, "--config", ".hadolint.yaml", "--no-color", *paths])
    assert result.returncode == 0, result.stdout + result.stderr


def test_hadolint_ignores_are_justified(repo):
    """Each ignored rule in .hadolint.yaml comes with a comment saying why."""
    lines = (repo / ".hadolint.yaml").read_text().splitlines()
    for i, line in enumerate(lines):
        match = re.match(r"\s*-\s*(DL\d+|SC\d+)\s*$", line)
        if match:
            assert lines[i - 1].strip().startswith("#"), f".hadolint.yaml ignores {match.group(1)} without a reason"


@pytest.mark.parametrize("image", IMAGES)
def test_base_images_and_stages(image, dockerfiles):
    dockerfile = dockerfiles[image]
    names = {s.name for s in dockerfile.stages if s.name}
    for stage in dockerfile.stages:
        assert stage.base == BASE_IMAGE or stage.base in names, f"{dockerfile.path}: FROM {stage.base}"
    assert dockerfile.chain(dockerfile.final)[0].base == BASE_IMAGE


def _dockerignore_patterns(repo: Path) -> list[tuple[bool, str]]:
    patterns = []
    for line in (repo / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negated = line.startswith("!")
        pattern = line.lstrip("!").strip("/")
        patterns.append((negated, pattern))
    return patterns


def _pattern_matches(pattern: str, path: str) -> bool:
    """Docker's matching of one .dockerignore pattern (``*``, ``?``, ``**``, ``[...]``) against a relative path."""
    regex, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            regex, i = regex + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            regex, i = regex + ".*", i + 2
        elif pattern[i] == "*":
            regex, i = regex + "[^/]*", i + 1
        elif pattern[i] == "?":
            regex, i = regex + "[^/]", i + 1
        elif pattern[i] == "[":
            close = pattern.index("]", i)
            regex, i = regex + pattern[i : close + 1], close + 1
        else:
            regex, i = regex + re.escape(pattern[i]), i + 1
    return re.fullmatch(regex, path) is not None


def excluded_from_context(repo: Path, path: str) -> bool:
    """Whether .dockerignore keeps ``path`` (relative, slash-separated) out of the build context.

    Like Docker: the last pattern matching the path or one of its parent folders decides; ``!`` re-includes.
    """
    parts = path.strip("/").split("/")
    candidates = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    excluded = False
    for negated, pattern in _dockerignore_patterns(repo):
        if any(_pattern_matches(pattern, c) for c in candidates):
            excluded = not negated
    return excluded


def test_dockerignore_keeps_heavy_and_private_folders_out(repo):
    for path in ("data", "data/suite/walk/mav0/cam0/data/1.png", ".venv/bin/python", "results/x.json",
                 ".git/config", "helm/arcoord/values.yaml", ".env", "services/gateway/tests/test_app.py",
                 "services/common/__pycache__/bus.cpython-311.pyc", "arcoord.egg-info/PKG-INFO"):
        assert excluded_from_context(repo, path), f"{path} would be sent to the Docker daemon"
    for path in ("pyproject.toml", "README.md", "services/gateway/app.py", "deploy/requirements/base.txt"):
        assert not excluded_from_context(repo, path), f"{path} is needed by the images but ignored"


@pytest.mark.parametrize("image", IMAGES)
def test_copy_sources_exist_in_the_build_context(image, dockerfiles, repo):
    dockerfile = dockerfiles[image]
    names = {s.name for s in dockerfile.stages if s.name}
    for stage in dockerfile.stages:
        for instruction in stage.instructions:
            if instruction["instruction"] not in ("COPY", "ADD"):
                continue
            words = [w for w in instruction["value"].split() if not w.startswith("--chown") and not w.startswith(
                "--chmod")]
            if words[0].startswith("--from="):
                assert words[0].split("=", 1)[1] in names, f"{dockerfile.path}: {instruction['content']}"
                continue
            assert instruction["instruction"] == "COPY", f"{dockerfile.path}: use COPY, not ADD"
            for source in words[:-1]:
                matches = list(repo.glob(source.rstrip("/"))) if any(c in source for c in "*?[") else [
                    repo / source]
                assert matches and all(m.exists() for m in matches), f"{dockerfile.path}: {source} does not exist"
                for match in matches:
                    relative = match.relative_to(repo).as_posix()
                    assert not excluded_from_context(repo, relative), f"{dockerfile.path}: {source} is dockerignored"


@pytest.mark.parametrize("image", IMAGES)
def test_entrypoint_runs_the_services_module(image, dockerfiles, repo):
    """ENTRYPOINT is ``python -m arcoord.X`` (exec form) and X's ``__main__.py`` exists."""
    dockerfile = dockerfiles[image]
    entrypoint = dockerfile.exec_form(dockerfile.final, "ENTRYPOINT")
    assert entrypoint and entrypoint[:2] == ["python", "-m"] and entrypoint[2].startswith("arcoord."), entrypoint
    module_dir = repo / "services" / Path(*entrypoint[2].split(".")[1:])
    assert (module_dir / "__main__.py").is_file(), (
        f"{dockerfile.path}: ENTRYPOINT runs {entrypoint[2]}, but {module_dir.relative_to(repo)}/__main__.py "
        "does not exist (yet)"
    )


@pytest.mark.parametrize("image", IMAGES)
def test_runs_as_non_root(image, dockerfiles):
    dockerfile = dockerfiles[image]
    users = dockerfile.instructions(dockerfile.final, "USER")
    assert users, f"{dockerfile.path}: no USER (the image would run as root)"
    user = users[-1]["value"].split(":")[0]
    assert user not in ("root", "0"), f"{dockerfile.path}: USER {user}"


@pytest.mark.parametrize("image", IMAGES)
def test_licence_label(image, dockerfiles):
    """Apache-2.0 everywhere but the ORB-SLAM3 engine image, which carries pyorbslam3's GPL-3.0 (as it declares)."""
    dockerfile = dockerfiles[image]
    labels = dockerfile.labels(dockerfile.final)
    assert labels.get("org.opencontainers.image.title") == f"arcoord-{image}"
    licence = labels.get("org.opencontainers.image.licenses")
    if image == GPL_IMAGE:
        declared = md.metadata("pyorbslam3").get("License")
        assert declared.startswith("GPL-3.0"), declared
        assert licence == declared, f"label {licence}, pyorbslam3 declares {declared}"
    else:
        assert licence == "Apache-2.0"
        assert licence == md.metadata("arcoord").get("License-Expression", md.metadata("arcoord").get("License"))


def test_orbslam3_image_builds_its_vocabulary(dockerfiles):
    """The ORB vocabulary is trained in a build stage and only the file reaches the runtime image."""
    dockerfile = dockerfiles[GPL_IMAGE]
    env = dockerfile.env(dockerfile.final)
    stage_runs = {s.name: " ".join(i["value"] for i in s.instructions if i["instruction"] == "RUN")
                  for s in dockerfile.stages}
    assert f"--out {env['ARCOORD_VOCABULARY']}" in stage_runs["vocabulary"]
    assert "arcoord vocab build --rendered" in stage_runs["vocabulary"]
    copies = [i["value"] for i in dockerfile.instructions(dockerfile.final, "COPY")]
    assert f"--from=vocabulary {env['ARCOORD_VOCABULARY']} {env['ARCOORD_VOCABULARY']}" in copies
    assert all("libgl1-mesa-dri" not in i["value"] for i in dockerfile.instructions(dockerfile.final, "RUN")), (
        "Mesa's drivers are for the vocabulary stage only")


@pytest.mark.parametrize("image", IMAGES)
def test_healthcheck_matches_the_ports(image, dockerfiles):
    """Servers have a HEALTHCHECK through deploy/healthcheck.py on a port the image sets and EXPOSEs."""
    dockerfile = dockerfiles[image]
    env = dockerfile.env(dockerfile.final)
    exposed = " ".join(i["value"] for i in dockerfile.instructions(dockerfile.final, "EXPOSE"))
    checks = dockerfile.instructions(dockerfile.final, "HEALTHCHECK")
    if image == "device":  # a client: nothing to check
        assert not checks
        return
    assert checks, f"{dockerfile.path}: no HEALTHCHECK"
    command = checks[-1]["value"]
    assert "/opt/arcoord/healthcheck.py" in command
    port_variable = "ARCOORD_GRPC_PORT" if '"grpc"' in command else re.search(r'"(ARCOORD_\w+_PORT)"', command)[1]
    assert env.get(port_variable), f"{dockerfile.path}: {port_variable} has no default"
    assert f"{env[port_variable]}/tcp" in exposed
    if "ARCOORD_METRICS_PORT" in env:
        assert f"{env['ARCOORD_METRICS_PORT']}/tcp" in exposed
    assert env.get("ARCOORD_HOST") == "0.0.0.0", "services must bind all interfaces inside a container"
