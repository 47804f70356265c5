# Two commands on a fresh machine: `make demo` and `make test` (see README.md).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip install --constraint constraints.txt
DEMO   ?= demo

CHAIN  ?= recipes/chains/cpu-P-wide1-plane.toml

.PHONY: demo test install install-test clean-demo reproduce replay

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Stamp files make a second `make` skip the install when nothing changed.
$(VENV)/.installed: pyproject.toml constraints.txt | $(BIN)/python
	$(PIP) --quiet -e '.[train]'
	touch $@

$(VENV)/.installed-test: pyproject.toml constraints.txt | $(BIN)/python
	$(PIP) --quiet -e '.[test]'
	touch $@ $(VENV)/.installed

install: $(VENV)/.installed
install-test: $(VENV)/.installed-test

demo: install
	DEMO=$(DEMO) BIN=$(BIN) bash scripts/demo.sh

# pytest exits 5 when it collects nothing: that counts as a failure, not a pass. The store
# tests (an S3-compatible server from the test extra) must run here, not skip.
test: install-test
	CNSV2_REQUIRE_STORE_TESTS=1 $(BIN)/python -m pytest -q -m "not slow"; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: no tests were collected" >&2; exit 1; fi; exit $$rc

# The shipped policy from nothing (data, stages, DAgger, export, evaluations; docs/results.md):
# each step is skipped once done, so the same command after an interruption goes on.
reproduce: install
	$(BIN)/cnstrain chain $(CHAIN)

# The shipped policy's last stage again from the committed predecessor, and its closed loop on
# near, cns and default (about half an hour): a check of the shipped weights.
replay: install
	$(BIN)/cnstrain chain recipes/chains/cpu-P-wide1-replay.toml

clean-demo:
	rm -rf $(DEMO)
