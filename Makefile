# make demo: simulate the paper's robot, calibrate, evaluate, print the table, write the figures.
# make test: the test suite.  Both create .venv and install everything on first use.
VENV   ?= .venv
PY     := $(VENV)/bin/python
ARMCAL := $(VENV)/bin/armcal
STAMP  := $(VENV)/.armcal-installed
DEMO   ?= demo-out

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -q --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	sh scripts/install-chromium.sh
	sh scripts/install-postgresql.sh
	$(PY) -m pytest

demo: $(STAMP)
	$(PY) -m armcal.demo --out $(DEMO)

bench: $(STAMP)
	$(PY) benchmarks/run.py

clean:
	rm -rf $(VENV) $(DEMO) src/*.egg-info
