# Two commands do all the set-up on a fresh machine:
#   make demo   learn on the built-in `paper` scene, run the paper's three tasks, write figures
#   make test   the whole test suite (CI runs exactly this)
# Each creates and uses the local virtual environment .venv by itself, and says what it does.
# Afterwards run the command line as .venv/bin/planshift, or `. .venv/bin/activate` first.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed

.PHONY: demo figures test test-fast browser servers bench serve bench-service docker-check clean

$(STAMP): pyproject.toml
	@echo "==> [1/3] creating the virtual environment $(VENV) with $(PYTHON)"
	$(PYTHON) -m venv $(VENV)
	@echo "==> [2/3] upgrading pip in $(VENV)"
	$(BIN)/python -m pip install --quiet --upgrade pip
	@echo "==> [3/3] installing planshift and its test extras into $(VENV) (1-2 min; pip reports each package)"
	$(BIN)/python -m pip install --progress-bar on -e '.[test]'
	@touch $(STAMP)
	@echo "==> set-up done: run .venv/bin/planshift --help (or '. .venv/bin/activate' and then planshift --help)"

demo: $(STAMP)
	$(BIN)/planshift demo --out out

# the README's picture: the overview page `make demo` draws
figures: demo
	cp out/overview.png docs/figures.png
	@echo "==> docs/figures.png updated from out/overview.png"

# the HTML replay's test drives Debian's chromium headless (tests/test_replay.py)
browser:
	@command -v chromium >/dev/null || { \
	  echo "==> installing chromium from Debian for the HTML replay's browser test (apt-get; needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

# the service's tests start a real PostgreSQL and redis-server from Debian's binaries (tests/conftest.py)
servers:
	@{ command -v redis-server >/dev/null && ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; } || { \
	  echo "==> installing postgresql and redis-server from Debian for the service's tests (apt-get; needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql redis-server >/dev/null; }

# -n 2: the suite on two cores (pytest-xdist), a file per worker at a time (--dist loadfile keeps a
# module's fixtures, such as a learned model, in one process); each worker starts its own servers.
# --no-loadscope-reorder: files go out in the collection order, longest first (tests/conftest.py
# LONGEST_FIRST), not by their number of tests, which left a 2-minute one-test file for the end
TEST_JOBS ?= 2

test: $(STAMP) browser servers
	$(BIN)/python -m pytest -q -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder

test-fast: $(STAMP) browser servers
	$(BIN)/python -m pytest -q -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder -m "not slow"

bench: $(STAMP)
	$(BIN)/python bench/sim_throughput.py

serve: $(STAMP)
	$(BIN)/planshift serve --host 127.0.0.1 --port 8000 --data-dir data

bench-service: $(STAMP) servers
	$(BIN)/python bench/service_load.py
	$(BIN)/python bench/service_load.py --replicas 2

docker-check:
	docker/check.sh

clean:
	rm -rf $(VENV) out .pytest_cache
