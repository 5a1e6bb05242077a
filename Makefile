# make demo   -- the main job (sets itself up)
# make test   -- the whole test suite (sets itself up)
# make bench  -- benchmarks that print figures
# make fuzz   -- 1,000,000 random frames into the ECU node
# make lint   -- ruff and mypy

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench fuzz lint clean setup native

setup: $(STAMP)

# the per-frame modules compiled by mypyc (ecu/native.py); rebuilt when one of them changed.
# Without a C compiler the build fails with a message and the Python sources run.
NATIVE_RECORD := build/native/lib/record.json
NATIVE_SOURCES := ecu/native.py ecu/nativebuild.py $(shell $(PYTHON) -m ecu.nativebuild sources)

native: $(NATIVE_RECORD)

$(NATIVE_RECORD): $(STAMP) $(NATIVE_SOURCES)
	$(PY) -m ecu.nativebuild build || echo "make: mypyc build failed: the Python sources run"

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# make demo LOG=out/demo.log also writes the bus to a candump log
demo: $(STAMP) native
	$(PY) -m sim_bus demo scenarios/fig3-perturbed.yaml --out out $(if $(LOG),--log $(LOG))

# pytest exits 5 when it collected no test: that is a failure of this project, not a pass.
test: $(STAMP) native
	@$(PY) -m pytest -q $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no test (exit 5): failing"; exit 1; fi; \
	exit $$rc

bench: $(STAMP) native
	$(PY) bench/run_all.py

fuzz: $(STAMP) native
	$(PY) -m sim_bus fuzz --frames 1000000 --seed 7

lint: $(STAMP)
	$(VENV)/bin/ruff check ecu sim_bus dbc tests bench
	$(VENV)/bin/mypy ecu sim_bus dbc bench

clean:
	-$(PY) -m ecu.nativebuild clean
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
