# arcoord: `make demo` runs the main job end to end, `make test` runs the test suite.
# Both set up a virtual environment in .venv first (Python 3.11, the pinned requirements).

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DATA   ?= data

.PHONY: setup demo test proto suite vocab models up bench fuzz clean

$(STAMP): pyproject.toml requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements.txt
	$(BIN)/pip install --quiet --no-deps -e .
	touch $@

setup: $(STAMP)

demo: setup
	$(BIN)/arcoord demo --out $(DATA)/demo --vocabulary $(DATA)/orb_vocabulary.txt --cache $(DATA)/sequences

test: setup
	$(BIN)/python -m pytest -q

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

clean:
	rm -rf $(VENV) $(DATA)/demo .pytest_cache
