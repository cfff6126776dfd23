"""Every image's Dockerfile: hadolint-clean, parseable, built on the shared base image (deploy/base.Dockerfile) without
redoing what it does, building from files that exist and reach the build context, running the service's entry point
as a non-root user, stating its licence."""

from __future__ import annotations

import importlib.metadata as md
import re
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
IMAGES = [
    "gateway", "decoder", "engine-orbslam3", "engine-vio", "engine-direct", "selector", "globalmap", "orchestrator",
    "device",
]
PYTHON_IMAGE = "python:3.11-slim-bookworm"  # python:3.11-slim pinned to Debian 12, the release CI runs on
# The shared base every image's runtime stage builds FROM: FROM ${BASE_IMAGE}, an ARG that `make images` and compose
# set to the base they build first, by default arcoord/base at the chart's appVersion (what `make images` tags).
BASE_ARG = "${BASE_IMAGE}"
BASE_REPOSITORY = "arcoord/base"
BASE_DOCKERFILE = Path("deploy/base.Dockerfile")
GPL_IMAGE = "engine-orbslam3"
APP_VERSION = yaml.safe_load((REPO / "helm/arcoord/Chart.yaml").read_text())["appVersion"]


def test_every_image_is_checked(deploy):
    assert sorted(IMAGES) == sorted(deploy.IMAGES), "the parametrised checks below cover every image arcoord builds"


def test_hadolint_passes_every_dockerfile(hadolint, deploy):
    """hadolint with the repository's .hadolint.yaml, the base image's Dockerfile too; any finding (infos too) fails."""
    paths = [str(p) for p in (*deploy.IMAGES.values(), *deploy.BASE_DOCKERFILES.values())]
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
def test_base_images_and_stages(image, dockerfiles, deploy):
    """Each stage builds FROM the pinned Python image (build stages), the shared base or an earlier stage; the runtime
    stage's chain starts at the shared base, which resolves to deploy/base.Dockerfile, itself on the Python image."""
    dockerfile = dockerfiles[image]
    names = {s.name for s in dockerfile.stages if s.name}
    for stage in dockerfile.stages:
        assert stage.base in (PYTHON_IMAGE, BASE_ARG) or stage.base in names, f"{dockerfile.path}: FROM {stage.base}"
    default = f"{BASE_REPOSITORY}:{APP_VERSION}"  # the chart's appVersion, the tag `make images` gives the base
    assert dockerfile.args.get("BASE_IMAGE") == default, f"{dockerfile.path}: no ARG BASE_IMAGE={default} before FROM"
    runtime = dockerfile.own(dockerfile.final)[0]
    assert runtime.base == BASE_ARG, f"{dockerfile.path}: the runtime stage builds FROM {runtime.base}, not {BASE_ARG}"
    assert deploy.BASE_DOCKERFILES[BASE_REPOSITORY] == BASE_DOCKERFILE
    base = dockerfile.parent(runtime)
    assert base is not None and base.path == BASE_DOCKERFILE
    assert [s.base for s in base.stages] == [PYTHON_IMAGE]
    assert dockerfile.chain(dockerfile.final)[0] is base.final


@pytest.mark.parametrize("image", IMAGES)
def test_images_leave_to_the_base_what_it_does(image, dockerfiles):
    """What deploy/base.Dockerfile does (Python's ENV, base.txt, the health check, user 10001) is not done again; its
    base.txt counts among the image's requirement groups; root only for the installs, then back to user 10001."""
    dockerfile = dockerfiles[image]
    base = dockerfile.parent(dockerfile.own(dockerfile.final)[0])
    assert base is not None, f"{dockerfile.path}: not built on the shared base"
    base_env = base.env(base.final)
    for stage in dockerfile.stages:
        runs = " ".join(i["value"] for i in stage.instructions if i["instruction"] == "RUN")
        assert "/tmp/requirements/base.txt" not in runs, f"{dockerfile.path}: installs base.txt again"
        assert not re.search(r"\b(groupadd|useradd)\b", runs), f"{dockerfile.path}: adds the base's user again"
        copies = " ".join(i["value"] for i in stage.instructions if i["instruction"] == "COPY")
        assert "deploy/healthcheck.py" not in copies, f"{dockerfile.path}: copies the base's health check again"
        if any(s is base.final for s in dockerfile.chain(stage)):
            own_env = {k for i in stage.instructions if i["instruction"] == "ENV" for k in _env_keys(i["value"])}
            assert not own_env & set(base_env), f"{dockerfile.path}: sets the base's {sorted(own_env & set(base_env))}"
    assert dockerfile.requirement_groups(dockerfile.final)[0] == "base"
    users = [i["value"] for i in dockerfile.instructions(dockerfile.final, "USER")]
    assert users[-1] == "10001:10001", f"{dockerfile.path}: runs as {users[-1]}, not the chart's user 10001"


def _env_keys(value: str) -> list[str]:
    return re.findall(r"([\w.\-]+)=", value)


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


@pytest.mark.parametrize("image", [*IMAGES, "base"])
def test_copy_sources_exist_in_the_build_context(image, dockerfiles, deploy, repo):
    dockerfile = dockerfiles[image] if image != "base" else deploy.parse_dockerfile(BASE_DOCKERFILE)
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
    copies = [i["value"] for i in dockerfile.instructions(dockerfile.final, "COPY")]
    assert "deploy/healthcheck.py /opt/arcoord/healthcheck.py" in copies, "the script is in the image (the base's)"
    port_variable = "ARCOORD_GRPC_PORT" if '"grpc"' in command else re.search(r'"(ARCOORD_\w+_PORT)"', command)[1]
    assert env.get(port_variable), f"{dockerfile.path}: {port_variable} has no default"
    assert f"{env[port_variable]}/tcp" in exposed
    if "ARCOORD_METRICS_PORT" in env:
        assert f"{env['ARCOORD_METRICS_PORT']}/tcp" in exposed
    assert env.get("ARCOORD_HOST") == "0.0.0.0", "services must bind all interfaces inside a container"
