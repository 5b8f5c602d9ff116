# evtool: `make demo` and `make test` work on a fresh machine (they create .venv).
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed-$(shell sha1sum pyproject.toml | cut -c1-12)
DEMO   ?= demo-out

.PHONY: demo test test-shuffled test-slow lint bench clean triton

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[all]'
	$(PY) -m runtime.device.warmup  # numba's cache, written at install (runtime/device/warmup.py)
	rm -f $(VENV)/.installed-*; touch $@

demo: $(STAMP)
	$(PY) -m toolkit.cli demo --out $(DEMO)

test: $(STAMP)
	-$(MAKE) -s triton  # best effort: without it the Triton tests skip
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy
	$(PY) -m pytest -q -n auto --dist loadfile --no-loadscope-reorder -p no:randomly  # one worker per core, a test file per worker, in conftest's order (xdist would sort the files by their number of tests: the 2-test guide last)

# the same suite in a random order (pytest-randomly; it prints the seed to rerun an order with
# -p randomly -p "randomly_seed=N"): every test builds what it needs
test-shuffled: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadfile -p randomly

# the minutes-long end-to-end checks the default run leaves out (pyproject's 'slow' marker)
test-slow: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadfile --no-loadscope-reorder -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) bench/voxel.py

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache .ruff_cache

# the real Triton server (tritonserver 2.51 from the nvidia-pytriton wheel, unpacked, not
# installed); tests/test_triton.py runs against it and skips without it
.triton/.unpacked:
	$(PY) -m pip download -q --no-deps nvidia-pytriton==0.7.0 -d .triton/wheel
	cd .triton && ../$(PY) -m zipfile -e wheel/nvidia_pytriton-0.7.0-*.whl . && rm -rf wheel
	chmod +x .triton/pytriton/tritonserver/bin/tritonserver
	$(PYTHON) -m venv .triton/env  # the python backend's interpreter: its stub needs numpy < 2
	.triton/env/bin/python -m pip install -q "numpy<2" onnxruntime
	touch $@

triton: $(STAMP) .triton/.unpacked
