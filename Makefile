# make demo   set up (first time) and run the main job
# make test   set up (first time) and run the tests
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test report setup clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,report]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/plant-emulator --road bump1 --damper mr --out results/demo

test: $(STAMP)
	$(BIN)/python -m pytest

report: $(STAMP)
	$(BIN)/hil-report --out report

clean:
	rm -rf $(VENV) results *.egg-info
