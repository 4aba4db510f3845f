# The README's two commands: `make demo` and `make test`. Each does all set-up on a fresh machine.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test clean bench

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
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/taichi-flow demo --out runs/demo --overwrite

test: $(STAMP)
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
