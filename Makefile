# Two commands on a fresh machine: `make demo` and `make test`. Each builds the venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast bench clean chromium

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/pipeline demo --workdir work/demo

test: $(STAMP) chromium
	$(BIN)/python -m pytest -q

# the same without the slow tier (kill -9 at random moments): for quick iterations
test-fast: $(STAMP) chromium
	$(BIN)/python -m pytest -q -m "not slow"

# The annotator's browser test drives Debian's Chromium (Playwright with executablePath;
# Playwright's own browser download cannot work offline). Installed when apt-get can;
# otherwise that one test skips and says why.
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  [ "$$(id -u)" = 0 ] && { apt-get install -y -q --no-install-recommends chromium >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q --no-install-recommends chromium >/dev/null 2>&1; }; } ; \
	  command -v chromium >/dev/null 2>&1 || echo "note: Debian chromium not installed; the annotator browser test will skip"; }

bench: $(STAMP)
	$(BIN)/python bench/runner_overhead.py
	$(BIN)/python bench/shot_split.py
	$(BIN)/python bench/sfm.py
	$(BIN)/python bench/ukf.py

clean:
	rm -rf work tests/artifacts .pytest_cache
