# FuseMap: `make demo` and `make test` work on a fresh machine (they install what is needed).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= out
DEMO_SCENE ?= office:5
DEMO_SIZE  ?= 320x240
DEMO_FRAMES ?= 40
DEMO_PORT  ?= 8000
# the stack's router (zenoh) port: another one when 7447 is taken, e.g. DEMO_ROUTER_PORT=17447
DEMO_ROUTER_PORT ?= 7447
DEMO_KEEP  ?=
# the newest job's id, from the API (the demo's viewer URL names it)
DEMO_LAST_JOB = import json, sys, urllib.request; print(json.load(urllib.request.urlopen(f"http://127.0.0.1:{sys.argv[1]}/jobs", timeout=10))["jobs"][-1]["id"])

.PHONY: install install-train system-deps browser-deps demo test test-fast bench train train-2d train-3d quantize-2d class-sizes clean

install: $(VENV)/.installed
install-train: $(VENV)/.installed-train

# open3d's wheel links libusb-1.0 at import time; Debian ships it as libusb-1.0-0.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	fi

# The viewer's browser test drives Debian's chromium, headless (no browser is downloaded).
browser-deps:
	@if ! command -v chromium >/dev/null 2>&1; then \
	  echo "installing chromium (for the viewer's browser test)"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq chromium >/dev/null; \
	fi

$(VENV)/.installed: requirements.txt pyproject.toml | system-deps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r requirements.txt
	$(BIN)/python -m pip install -q --no-deps -e .
	touch $@

# torch and torchvision: training, ONNX export and the Mask R-CNN export test; never run time.
$(VENV)/.installed-train: requirements-train.txt $(VENV)/.installed
	$(BIN)/python -m pip install -q -r requirements-train.txt
	touch $@

# The whole pipeline on the embedded synthetic scene: the stack up, one job, its map and OMQ, the
# viewer's URL, down (DEMO_KEEP=1 leaves the stack up to look at the map in the viewer).
demo: install
	mkdir -p $(OUT)/demo
	$(BIN)/fusemap sim preview --scene $(DEMO_SCENE) --time day --out $(OUT)/demo/preview.png
	$(BIN)/fusemap up --dir $(OUT)/stack --api-port $(DEMO_PORT) --router tcp/127.0.0.1:$(DEMO_ROUTER_PORT)
	$(BIN)/fusemap job --api http://127.0.0.1:$(DEMO_PORT) --source $(DEMO_SCENE) --option frames=$(DEMO_FRAMES) \
	    --option size=$(DEMO_SIZE) --option time=day --out $(OUT)/demo; rc=$$?; \
	    url="http://127.0.0.1:$(DEMO_PORT)/viewer?job=$$($(BIN)/python -c '$(DEMO_LAST_JOB)' $(DEMO_PORT))"; \
	    if [ -n "$(DEMO_KEEP)" ] && [ "$(DEMO_KEEP)" != 0 ]; then \
	      echo "the stack stays up (DEMO_KEEP=$(DEMO_KEEP)); stop it with: $(BIN)/fusemap down --dir $(OUT)/stack"; \
	      echo "viewer: $$url"; \
	    else \
	      $(BIN)/fusemap down --dir $(OUT)/stack; \
	      echo "viewer: $$url (the stack is down now: DEMO_KEEP=1 make demo keeps it up to look)"; \
	    fi; exit $$rc

test: install install-train browser-deps
	$(BIN)/python -m pytest

test-fast: install install-train
	$(BIN)/python -m pytest -m "not slow"

# Reproducible training from fixed seeds on the CPU; each writes the ONNX file and its model card.
train: train-2d train-3d class-sizes

train-2d: install-train
	$(BIN)/python -m training.train_instance2d --out fusemap/models/weights/instance2d.onnx

# the 2D model in INT8 (not committed: 1.5x faster at 640x480, AP50 -0.003 / -0.011 on test; docs/benchmarks.md)
quantize-2d: install-train
	$(BIN)/python -m training.quantize_instance2d --out fusemap/models/weights/instance2d_int8.onnx

train-3d: install-train
	$(BIN)/python -m training.train_pointcls --out fusemap/models/weights/pointcls.onnx
	$(BIN)/python -m training.train_votenet --out fusemap/models/weights/votenet.onnx

# the mapper's class-size prior, from the train split's ground truth (about a second)
class-sizes: install
	$(BIN)/python -m training.class_sizes --out fusemap/mapping/class_sizes.json

bench: install
	$(BIN)/python bench/bench_sim.py

clean:
	rm -rf $(OUT) .pytest_cache
