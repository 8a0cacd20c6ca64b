# One virtual environment per checkout; every target sets it up first.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench setup clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; install Python 3.11 or run make PYTHON=/path/to/python3.11"; exit 1; }
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	@touch $(STAMP)

setup: $(STAMP)

## make demo: the main job (see README). Every target first compiles the simulation core once (numba, cached
## on disk in .numba-cache/, keyed by the sources: about 100-160 s on a fresh checkout of a loaded 2-core
## machine and after a change to a kernel's source, seconds afterwards)
demo: $(STAMP)
	$(BIN)/python -m teleop.warm
	$(BIN)/teleop demo

## make view: open the newest demo's recordings in the native viewer (needs a display; RUN=DIR for another
## run folder; on a headless host use 'teleop demo --rerun serve' and a browser instead)
.PHONY: view
view: $(STAMP)
	@run="$(RUN)"; [ -n "$$run" ] || run=$$(ls -td runs/demo-* 2>/dev/null | head -1); \
	 [ -n "$$run" ] || { echo "make view: no runs/demo-* folder yet: run 'make demo' first" >&2; exit 2; }; \
	 files=$$(find "$$run" -name '*.rrd' | sort); \
	 [ -n "$$files" ] || { echo "make view: no .rrd files under $$run" >&2; exit 2; }; \
	 echo "$(BIN)/rerun $$files"; exec $(BIN)/rerun $$files

## make test: the test suite
test: $(STAMP)
	$(BIN)/python -m teleop.warm
	$(BIN)/python -m pytest -q --durations=15

## make bench: performance figures (not part of the test suite); make bench ARGS="--only sweep" for one part
bench: $(STAMP)
	$(BIN)/python -m teleop.warm
	$(BIN)/python -m bench $(ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache .numba-cache

## make compose-demo: the demo as containers (docker-compose.yml): builds the image (BASE=IMAGE overrides its
## base, BASE=local builds on a Debian base made here with debootstrap; RELAY=1 runs master -> link -> slave),
## runs it, checks it like `make demo`, prints the run folder and tears everything down (docs/compose.md)
.PHONY: test-browser
## make test-browser: the live web viewer looked at, and the operator page driven, in headless Chromium (needs Debian's chromium and
## chromium-driver; 1-2 minutes on 2 cores: not part of make test)
test-browser: $(STAMP)
	TELEOP_BROWSER_TEST=1 $(BIN)/python -m pytest -q tests/teleop/test_web_view.py tests/teleop/test_operator_browser.py

.PHONY: compose-demo test-compose
## make test-compose: the compose tests including the demo on a real Docker engine (started here if installed;
## 2-4 minutes: not part of make test)
test-compose: $(STAMP)
	TELEOP_COMPOSE_DEMO=1 $(BIN)/python -m pytest -q tests/test_compose.py

compose-demo: $(STAMP)
	$(BIN)/python tests/compose/compose_demo.py $(if $(BASE),--base $(BASE)) $(if $(RELAY),--relay)
