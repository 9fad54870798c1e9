# make test: create .venv, install the project with its test extra (only when pyproject.toml changed), run the suite.
# make demo: the end-to-end pipeline on the embedded default scene.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: test demo install bench-ops clean

$(VENV)/bin/python:
	$(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(VENV)/bin/python
	$(VENV)/bin/python -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	JAX_PLATFORMS=cpu $(VENV)/bin/python -m pytest -n auto --dist loadgroup -q --durations=25 tests

demo: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(VENV)/bin/python -m jaxhand demo --out out

bench-ops: $(STAMP)
	$(VENV)/bin/python experiments/ops/bench_ops.py

clean:
	rm -rf $(VENV) out .pytest_cache
