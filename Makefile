# UFG Studio. `make run` = set up and start the studio; `make test` = set up and run every test.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: run test bench venv system-deps web-deps lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Re-install when the project's dependency list changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

# Debian packages the tests need: PostgreSQL (a throwaway server per test session) and chromium (browser tests).
system-deps:
	@bash scripts/system-deps.sh

# npm packages served by the web pages (MediaPipe Hands runs in the browser, no CDN).
web-deps:
	@if [ -f web/package.json ]; then cd web && { [ -d node_modules ] && [ node_modules -nt package.json ] || npm install --no-audit --no-fund --loglevel=error; }; fi

# The studio runs without npm; only the webcam page needs MediaPipe Hands from it.
run: venv
	@$(MAKE) --no-print-directory web-deps || echo "warning: npm install failed: the webcam page (capture.html) will not track hands" >&2
	$(BIN)/ufg serve

test: venv system-deps web-deps
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: venv
	@for b in bench/*.py; do echo "# $$b" >&2; $(BIN)/python $$b || exit $$?; done

lint: venv
	$(BIN)/ruff check server annotation_db tests bench

clean:
	rm -rf $(VENV) .pytest_cache
