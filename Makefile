# Yingzao developer commands. `make test` does all set-up on a fresh machine.
#
#   make test         lint, build the extension zip, run engine and add-on tests
#   make demo         photos of the sample bracket set to demo/out/yingzao_demo.blend, preview.png, labels.png
#   make env          create both virtual environments (idempotent, fast when present)
#   make build        dist/yingzao-<version>.zip via Blender's extension build tool
#   make validate     check the manifest with Blender's extension tool
#   make lint         ruff check, ruff format --check, and mypy on the core, the records, the stages and the runner
#   make clean        remove dist/ and caches (keeps the environments)
#   make ipsa-weights retrain engine/weights/ipsa.pt (renders the sample scenes first; IPSA_STEPS=1500 ~1 h on 2 cores)
#   make ipsa-ablation the IPSA ablation: 5 variants x 3 seeds on the pretrained encoder, same batches (~75 min)

PYTHON ?= python3.11
ENGINE_VENV := .venv-engine
BLENDER_VENV := .venv-blender
ENGINE_PY := $(ENGINE_VENV)/bin/python
BLENDER_PY := $(BLENDER_VENV)/bin/python
BLENDER_EXT := $(BLENDER_VENV)/lib/python3.11/site-packages/bpy/5.0/scripts/addons_core/bl_pkg/cli/blender_ext.py
VERSION := $(shell sed -n 's/^version = "\(.*\)"/\1/p' blender_manifest.toml)
ZIP := dist/yingzao-$(VERSION).zip
PYTEST_ARGS ?=
IPSA_RENDERS ?= /tmp/yingzao-ipsa-renders
IPSA_STEPS ?= 1500
IPSA_ENCODER ?= efficientnet-lite0
IPSA_ABLATION_STEPS ?= 200

.PHONY: test demo env env-engine env-blender build validate lint test-engine test-addon clean ipsa-renders ipsa-weights \
	ipsa-ablation

test: env lint build test-engine test-addon

env: env-engine env-blender

# The demo: render the bracket sample (cached in demo/cache), run the engine from the add-on's Start (draft, CPU),
# import, save and render. DEMO_ARGS passes options, e.g. DEMO_ARGS="--samples 16".
demo: env
	$(BLENDER_PY) tools/demo.py --out demo/out $(DEMO_ARGS)

env-engine: $(ENGINE_VENV)/.installed
env-blender: $(BLENDER_VENV)/.installed

$(ENGINE_VENV)/.installed: engine/requirements.txt engine/requirements-ray.txt tests/requirements-engine.txt
	test -x $(ENGINE_PY) || $(PYTHON) -m venv $(ENGINE_VENV)
	$(ENGINE_PY) -m pip install --quiet -r tests/requirements-engine.txt
	touch $@

$(BLENDER_VENV)/.installed: tests/requirements-blender.txt
	test -x $(BLENDER_PY) || $(PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_PY) -m pip install --quiet -r tests/requirements-blender.txt
	touch $@

build: env-blender
	mkdir -p dist
	rm -f $(ZIP)
	$(BLENDER_PY) $(BLENDER_EXT) build --source-dir . --output-filepath $(ZIP)

validate: env-blender
	$(BLENDER_PY) $(BLENDER_EXT) validate .

lint: env-engine
	$(ENGINE_VENV)/bin/ruff check .
	$(ENGINE_VENV)/bin/ruff format --check .
	$(ENGINE_VENV)/bin/mypy

test-engine: env-engine
	$(ENGINE_VENV)/bin/pytest tests/engine $(PYTEST_ARGS)

test-addon: env-blender env-engine
	YINGZAO_ENGINE_PYTHON=$(abspath $(ENGINE_PY)) $(BLENDER_VENV)/bin/pytest tests/addon $(PYTEST_ARGS)

# IPSA's training and test renders: seeds 1-4 of every sample scene train, seed 0 (the demo's) is held out.
ipsa-renders: env-blender
	for scene in bracket wall stele street portal; do \
	  test -f $(IPSA_RENDERS)/train/$$scene-4/manifest.json || $(BLENDER_PY) tools/samples.py --scene $$scene \
	    --photos 12 --size 400x300 --seed 1 --variants 4 --out $(IPSA_RENDERS)/train || exit 1; \
	  test -f $(IPSA_RENDERS)/test/$$scene-0/manifest.json || $(BLENDER_PY) tools/samples.py --scene $$scene \
	    --photos 8 --size 400x300 --seed 0 --out $(IPSA_RENDERS)/test/$$scene-0 || exit 1; \
	done

ipsa-weights: env-engine ipsa-renders
	$(ENGINE_PY) -m engine.ipsa.train --renders $(IPSA_RENDERS)/train --test-renders $(IPSA_RENDERS)/test \
	  --steps $(IPSA_STEPS) --encoder $(IPSA_ENCODER) --out engine/weights/ipsa.pt

ipsa-ablation: env-engine
	$(ENGINE_PY) -m engine.bench ipsa --encoders efficientnet-lite0 --seeds 0,1,2 --steps $(IPSA_ABLATION_STEPS) \
	  --crop 160

clean:
	rm -rf dist .pytest_cache .ruff_cache
	find . -name __pycache__ -not -path './.venv*' -prune -exec rm -rf {} +
