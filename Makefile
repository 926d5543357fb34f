# Two commands do all the set-up on a fresh clone (README.md):
#   make demo   - create .venv, install, run the main job
#   make test   - create .venv, install, run the test suite
# and two more build what the README shows:
#   make docs   - the API reference from the docstrings, build/api/ (fails on a broken reference)
#   make images - the README's pictures, docs/images/ (records episodes; needs chromium)
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test test-fast lint bench docs images

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# The CPU build of torch first: a bare `torch` requirement would pull a CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,ray]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(BIN)/hyplan demo

test: setup
	$(BIN)/ruff check .
	$(BIN)/pytest -q

test-fast: setup
	$(BIN)/pytest -q -m "not slow and not browser"

bench: setup
	$(BIN)/hyplan bench all

docs: setup
	$(BIN)/python docs/build_api.py --out build/api

# The README's pictures: HyPlan drives one scene of each kind of occlusion (trial-capped, so
# the episodes hardly depend on the machine's load), the viewer is photographed in headless
# Chromium (tests/viewer/screenshot.py), and the benchmark report's plot is copied.
IMAGE_RUN := runs/readme-images
SHOT := $(BIN)/python -m tests.viewer.screenshot
SCENE_SHOT := --close --scene-only --width 1280 --height 560 --max-width 600
images: setup
	rm -rf $(IMAGE_RUN)
	$(BIN)/hyplan evaluate --agent hyplan --scene S3/test/0659 --scene S1C/test/0346 \
	  --scene S9/test/0265 --max-trials 3 --out $(IMAGE_RUN)
	$(SHOT) $(IMAGE_RUN)/hyplan__S3-test-0659__seed0.mcap --out docs/images/viewer.png \
	  --step ped+1 --width 1280 --height 860 --max-width 1000
	$(SHOT) $(IMAGE_RUN)/hyplan__S3-test-0659__seed0.mcap --out docs/images/scene-parked-car.png \
	  --step ped-6 $(SCENE_SHOT)
	$(SHOT) $(IMAGE_RUN)/hyplan__S1C-test-0346__seed0.mcap \
	  --out docs/images/scene-incoming-car.png --step ped+8 $(SCENE_SHOT)
	$(SHOT) $(IMAGE_RUN)/hyplan__S9-test-0265__seed0.mcap --out docs/images/scene-intersection.png \
	  --step ped-2 $(SCENE_SHOT)
	cp results/rates.png docs/images/results.png
