# The README's two commands: `make demo` and `make test`. Each does all set-up on a fresh machine.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint clean bench warm-cache

$(STAMP): pyproject.toml
	@if [ "$$(id -u)" = "0" ] && ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0 libgomp1) >/dev/null || \
	  echo "warning: could not install libusb-1.0-0 (Open3D needs it)"; fi
	@if [ "$$(id -u)" = "0" ] && ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then \
	  (apt-get update -qq && apt-get install -y -qq mesa-vulkan-drivers) >/dev/null || \
	  echo "warning: could not install mesa-vulkan-drivers (the headless Rerun viewer test needs a Vulkan driver)"; fi
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,av2]'
	@$(BIN)/pip install -q -e '.[realsense]' || \
	  echo "warning: pyrealsense2 did not install here (the RealSense tests are skipped)"
	@$(MAKE) --no-print-directory warm-cache
	touch $(STAMP)

setup: $(STAMP)

# Fills Taichi's offline cache (~/.cache/taichi, or TI_OFFLINE_CACHE_FILE_PATH) with the kernels a
# plain fit compiles, so that a first `fit` does not pay the compile: two tiny plain fits, a 5-frame
# 64x48 RGB-D recording (rigid + appearance guide, warm start, grid field; 3 frames miss two kernel
# variants a longer recording compiles) and a 2-frame point-cloud pair (the LiDAR preset, its static
# hold). A failure only warns: the first real fit then compiles as before (BENCHMARKS.md, "A first fit: compilation").
warm-cache:
	@d=$$(mktemp -d) && echo "warming Taichi's kernel cache (two tiny fits, ~15-60 s)" && \
	if ( $(BIN)/taichi-flow -q synth $$d/rgbd --frames 5 --width 64 --height 48 && \
	  $(BIN)/taichi-flow -q fit $$d/rgbd --out $$d/rgbd-run --max-steps 2 --no-rrd && \
	  $(BIN)/python -c "import sys, os, numpy as np; d = sys.argv[1]; os.makedirs(d); r = np.random.default_rng(0); \
	    g = np.c_[r.uniform(-8, 8, (1500, 2)), r.normal(0, 0.02, 1500)]; b = r.uniform(-1, 1, (500, 3)) + [0, 0, 1]; \
	    [np.save(os.path.join(d, f'{t:06d}.npy'), np.r_[g, b + [0.5 * t, 0, 0]].astype(np.float32)) for t in range(2)]" $$d/lidar && \
	  $(BIN)/taichi-flow -q fit $$d/lidar --out $$d/lidar-run --max-steps 2 --no-rrd \
	  ) >$$d/log 2>&1; then rm -rf $$d; \
	else echo "warning: warming Taichi's kernel cache failed (a first fit will compile its kernels); the log's end:"; \
	  tail -n 5 $$d/log; rm -rf $$d; fi

demo: $(STAMP)
	$(BIN)/taichi-flow demo --out runs/demo --overwrite

# Style and architecture (settings in pyproject.toml): lint, format, the import contracts
# (docs/architecture.md), types of the public API.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports
	$(BIN)/mypy

test: $(STAMP) lint
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup --durations=15 tests

clean:
	rm -rf $(VENV) runs

# The side-by-side benchmarks against the PyTorch reference (BENCHMARKS.md). The reference runs
# from its own virtual environment: torch is no dependency of taichi-flow.
REF_VENV ?= .venv-ref
# the CPU build of torch; override on a CUDA machine, e.g. make bench TORCH=torch
TORCH ?= torch==2.13.0
$(REF_VENV)/.installed:
	$(PY) -m venv $(REF_VENV)
	$(REF_VENV)/bin/pip install -q "$(TORCH)" scipy numpy opencv-python-headless
	touch $@

bench: $(STAMP) $(REF_VENV)/.installed
	$(BIN)/python benchmarks/bench_step.py --points 6000 --steps 10 --arch auto --reference-python $(REF_VENV)/bin/python
	$(BIN)/python benchmarks/compare_reference.py --reference-python $(REF_VENV)/bin/python --out runs/compare_reference.json
