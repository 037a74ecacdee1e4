# Valun: `make demo` runs the Valun Bay search mission, `make test` the tests.
# Both create or reuse .venv/ and install what they need.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install bench clean

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	# MAVProxy (tests/test_mavproxy_sim.py, test_plan_missions.py) without its declared
	# opencv-python and vtk: the console needs neither, and opencv-python would replace
	# the headless cv2 with one that needs libGL
	$(PY) -m pip install -q --no-deps 'MAVProxy>=1.8.70' && $(PY) -m pip install -q defusedxml pynmeagps
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/valun demo $(ARGS)

test: $(STAMP)
	bash deploy/install_system_deps.sh
	$(PY) -m pytest -q -p no:cacheprovider --durations=30 $(ARGS)

clean:
	rm -rf runs .pytest_cache
