# arcoord: `make demo` runs the main job end to end, `make test` runs the test suite.
# Both set up a virtual environment in .venv first (Python 3.11, the pinned requirements).

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DATA   ?= data

.PHONY: setup demo test kube proto suite vocab models up bench fuzz clean images

$(STAMP): pyproject.toml requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements.txt
	$(BIN)/pip install --quiet --no-deps -e .
	touch $@

setup: $(STAMP)

demo: setup
	$(BIN)/arcoord demo --out $(DATA)/demo --vocabulary $(DATA)/orb_vocabulary.txt --cache $(DATA)/sequences

test: setup kube
	$(BIN)/python -m pytest -q

# kube-apiserver, kube-scheduler and kube-controller-manager built from Debian's source, and Debian's etcd, for the
# tests of the kubernetes backend and the chart (tests/k8s); cached in ~/.cache/arcoord, about 6 minutes the first time.
kube:
	bash tests/k8s/build-control-plane.sh

# Coverage-guided fuzzing of every parser an outsider reaches, the full run (results/fuzz.json; `make test`
# runs a short one).
fuzz: setup
	$(BIN)/arcoord fuzz --preset full --json results/fuzz.json

# Protobuf + gRPC code from proto/arcoord/v1 into services/common/pb (a test fails when it is stale).
proto: setup
	$(BIN)/python proto/generate.py

# The local stack (in-process Zenoh router, gateway, orchestrator API) until Ctrl-C.
up: setup
	$(BIN)/arcoord up

# The standard benchmark suite (rendered once, reused on reruns).
suite: setup
	$(BIN)/arcoord dataset suite --out $(DATA)/suite

# The learned selector's shipped models (deploy/selector-models, one per standard engine set), retrained from the
# suite's training sequences and the training set (both rendered if needed; the engines' runs are cached).
MODELS := deploy/selector-models
models: suite
	$(BIN)/arcoord dataset suite --set training --out $(DATA)/selector-train
	$(BIN)/arcoord selector train --data $(DATA)/suite $(DATA)/selector-train --engines vio,orbslam3-mono-inertial \
		--vocabulary $(DATA)/orb_vocabulary.txt --validation table1 --out $(MODELS)/vio+orbslam3-mono-inertial.pt
	$(BIN)/arcoord selector train --data $(DATA)/suite $(DATA)/selector-train \
		--engines vio,orbslam3-mono-inertial,direct --vocabulary $(DATA)/orb_vocabulary.txt \
		--validation table1 --out $(MODELS)/vio+orbslam3-mono-inertial+direct.pt

# An ORB vocabulary for ORB-SLAM3, trained on views the renderer makes (none can be downloaded).
vocab: setup
	$(BIN)/arcoord vocab build --rendered 240 --out $(DATA)/orb_vocabulary.txt

# Every image arcoord builds (each services/**/Dockerfile) after their shared base (deploy/base.Dockerfile), named as
# the chart and compose name them: $(REGISTRY)arcoord/<name>:$(TAG), <name> the Dockerfile's folder under services/
# (engines/vio: engine-vio). E.g. `make images REGISTRY=registry.example.com/ TAG=dev` (REGISTRY ends with "/",
# like the chart's global.imageRegistry); the tag defaults to the chart's appVersion, the images' default tag.
# Each image builds FROM the base just built (--build-arg BASE_IMAGE), whatever REGISTRY and TAG are.
REGISTRY ?=
TAG      ?= $(shell sed -n 's/^appVersion: *"*\([^"]*\)"*$$/\1/p' helm/arcoord/Chart.yaml)
DOCKER   ?= docker
IMAGE_DOCKERFILES := $(sort $(shell find services -name Dockerfile -not -path '*/tests/*'))
image_name = $(subst engines-,engine-,$(subst /,-,$(patsubst services/%/Dockerfile,%,$(1))))
BASE_IMAGE = $(REGISTRY)arcoord/base:$(TAG)
define build_image
	$(DOCKER) build -f $(1) --build-arg BASE_IMAGE=$(BASE_IMAGE) -t $(REGISTRY)arcoord/$(call image_name,$(1)):$(TAG) .

endef
images:
	@command -v $(DOCKER) >/dev/null 2>&1 || { \
		echo "make images: '$(DOCKER)' not found: install Docker (https://docs.docker.com/engine/install/)," \
			"or name another client with DOCKER=..." >&2; exit 1; }
	$(DOCKER) build -f deploy/base.Dockerfile -t $(BASE_IMAGE) .
	$(foreach f,$(IMAGE_DOCKERFILES),$(call build_image,$(f)))

clean:
	rm -rf $(VENV) $(DATA)/demo .pytest_cache
