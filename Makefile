# Set-up and entry points (see README.md and INTERFACES in docs/).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
SITE   := resources/sites/demo.json
OUT    ?= out/demo
# The demo's simulated devices are kept out of the user's real fleet database.
DEMO_DB ?= out/demo-calibration.db

.PHONY: venv run test bench clean system-deps dist dist-test

venv: $(STAMP)

system-deps:
	@./packaging/system-deps.sh

$(STAMP): pyproject.toml packaging/system-deps.sh
	@PYTHON=$(PYTHON) ./packaging/system-deps.sh
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV) || { \
	    echo "Cannot create $(VENV): install python3-venv (apt-get install python3-venv)"; exit 1; }
	$(BIN)/python -m pip install -q --disable-pip-version-check -e '.[test]'
	@touch $(STAMP)

# The wizard on the built-in demo site; without a display, the headless commissioning flow.
run: venv
	@if [ -n "$$DISPLAY$$WAYLAND_DISPLAY" ]; then \
	    mkdir -p out && $(BIN)/uwbc wizard --simulate $(SITE) --db $(DEMO_DB); \
	else \
	    mkdir -p out; echo "No display found: running the headless commissioning flow on the demo site instead."; \
	    $(BIN)/uwbc commission --simulate $(SITE) --survey resources/sites/demo_survey.csv -o $(OUT) --db $(DEMO_DB) \
	        && echo "Results written to $(OUT)/"; \
	fi

test: venv
	QT_QPA_PLATFORM=offscreen $(BIN)/python -m pytest -q

bench: venv
	QT_QPA_PLATFORM=offscreen $(BIN)/python -m tests.bench

# The PyInstaller one-folder bundle dist/uwbc/ and the Linux release archive (packaging/README.md).
DIST_STAMP := $(VENV)/.dist-stamp
$(DIST_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q --disable-pip-version-check -e '.[test,dist]'
	@touch $(DIST_STAMP)

dist: $(DIST_STAMP)
	@PYTHON=$(BIN)/python ./packaging/build-dist.sh

# Smoke test of the built bundle (not part of make test): version, headless commissioning of
# the demo site, the wizard's autopilot offscreen, all from the unpacked release archive.
dist-test: venv
	@PYTHON=$(BIN)/python ./packaging/dist-test.sh

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .hypothesis
