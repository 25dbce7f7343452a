# Two commands set everything up on a fresh machine: `make demo` (the main job) and `make test`.
# Both create or reuse the virtual environment in $(VENV).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.zole-installed

.PHONY: demo test bench venv clean

venv: $(STAMP)

# requirements.txt: everything, the `train` extra included, for the tests (setup.py's own
# install_requires are the torch-free runtime); zole/commands.py: the console entry points.
$(STAMP): requirements.txt setup.py zole/commands.py
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-build-isolation --no-deps -e .
	touch $(STAMP)

# make demo runs the demo preset: the cpu preset with two changes to Algorithm 1, half its
# learning rate and 600 iterations (zole/training/presets.py, README "make demo"): each target
# crop's D mapped to StereoSGBM's level and spread, the target and synthetic pairs resized to
# the scale at which validation and testing feed the network (320 -> 427), lr 2.5e-5, and
# validation on 96 pairs every 120 iterations, 38% target pairs per batch (the paper: 19%),
# the target L1 weighted towards textured pixels (--target-texture 6),
# no L1 label where StereoSGBM and D differ by more than 3 px (--sgbm-disagreement 3);
# the model it exports, runs/zole/adapted.pt, is
# best.pt blended with the start (0.3 x the start's weights + 0.7 x best.pt's). `make demo
# DEMO_PRESET=cpu` runs Algorithm 1 as published (360 iterations; its adapted.pt is best.pt).
DEMO_PRESET ?= demo

test: $(STAMP)
	$(PY) -m pytest -q tests

demo: $(STAMP)
	$(PY) tools/train_zole.py --overwrite --preset $(DEMO_PRESET)
	$(PY) tools/export_onnx.py --checkpoint runs/zole/adapted.pt --output runs/zole/zole.onnx
	$(PY) tools/make_pairs.py --dataset phone --split test --count 2 --output runs/phone_pairs
	$(PY) tools/infer_onnx.py --model runs/zole/zole.onnx --left-dir runs/phone_pairs/left \
		--right-dir runs/phone_pairs/right --output-dir runs/zole/onnx_disparity \
		--colorize-dir runs/zole/onnx_disparity

bench: $(STAMP)
	$(PY) benchmarks/bench_layers.py

clean:
	rm -rf $(VENV) build *.egg-info
