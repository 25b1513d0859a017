# UFG Studio. `make run` = set up and start the studio; `make test` = set up and run every test.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: run test bench venv capture-venv system-deps web-deps polar lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Re-install when the project's dependency list changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[dev,learn,cluster]'
	touch $(STAMP)

venv: $(STAMP)

# `ufg capture` (webcam / video -> MediaPipe -> the studio) runs in a venv of its own: mediapipe 0.10.21, the last one
# that bundles its hand model, pins numpy<2 and opencv-contrib-python, which cannot sit next to the studio's numpy>=2
# and opencv-python-headless. Our package goes on its path with a .pth file (no dependencies: the client imports only
# server.capture_client, server.client and server.errors). Python 3.11 or 3.12: the studio needs 3.11+, mediapipe
# 0.10.21 has wheels up to 3.12.
CAPTURE_VENV := .venv-capture
CAPTURE_STAMP := $(CAPTURE_VENV)/.installed
$(CAPTURE_STAMP): Makefile
	$(PY) -m venv $(CAPTURE_VENV)
	$(CAPTURE_VENV)/bin/pip install --quiet --disable-pip-version-check 'mediapipe==0.10.21' 'websockets>=12' 'httpx>=0.27'
	$(CAPTURE_VENV)/bin/python -c 'import sysconfig; open(sysconfig.get_paths()["purelib"] + "/ufg-studio.pth", "w").write("$(CURDIR)\n")'
	$(CAPTURE_VENV)/bin/python -c 'import mediapipe.python.solutions.hands, cv2, numpy, websockets, httpx, server.capture_client'
	touch $(CAPTURE_STAMP)

capture-venv: $(CAPTURE_STAMP)

# Debian packages the tests need: PostgreSQL (a throwaway server per test session) and chromium (browser tests).
system-deps:
	@bash scripts/system-deps.sh

# The force-closure test's polar start search (server/grasp/polar.py), plain C called through ctypes. Without a C
# compiler the studio still runs: the same answers, slower (system-deps installs gcc for the tests).
POLAR := server/grasp/_polar.so
$(POLAR): server/grasp/_polar.c
	@if command -v $(CC) >/dev/null 2>&1; then \
		$(CC) -O2 -std=c99 -Wall -Wextra -shared -fPIC -o $@ $< -lm; \
	else \
		echo "warning: no C compiler ($(CC)): $@ not built; force closure runs without its polar start (slower)" >&2; \
	fi

polar: $(POLAR)

# npm packages served by the web pages (MediaPipe Hands runs in the browser, no CDN).
web-deps:
	@if [ -f web/package.json ]; then cd web && { [ -d node_modules ] && [ node_modules -nt package.json ] || npm install --no-audit --no-fund --loglevel=error; }; fi

# The studio runs without npm; only the webcam page needs MediaPipe Hands from it.
run: venv polar
	@$(MAKE) --no-print-directory web-deps || echo "warning: npm install failed: the webcam page (capture.html) will not track hands" >&2
	$(BIN)/ufg serve

# The lint and type check run first, so CI (.ci/run -> make test) enforces both. The installs run side by side (pip,
# apt and npm wait on the network and the disk), then the lint beside the capture venv's pip install; the suite runs
# in two phases (scripts/run-tests.sh: most of it on two workers, then the browser and timed tests alone).
test:
	$(MAKE) --no-print-directory -j3 --output-sync=target venv system-deps web-deps
	$(MAKE) --no-print-directory -j3 --output-sync=target polar lint capture-venv
	PY=$(BIN)/python bash scripts/run-tests.sh $(PYTEST_ARGS)

bench: venv polar
	@for b in bench/*.py; do echo "# $$b" >&2; $(BIN)/python $$b || exit $$?; done

# ruff, then mypy on what [tool.mypy] in pyproject.toml lists (all of server/ and annotation_db; strict on server/human,
# retarget, grasp); its cache (.mypy_cache/) makes a second run a few seconds.
lint: venv
	$(BIN)/ruff check server annotation_db tests bench
	$(BIN)/mypy

clean:
	rm -rf $(VENV) $(CAPTURE_VENV) .pytest_cache $(POLAR)
