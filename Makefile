# Two commands do all the set-up on a fresh machine:
#   make demo   learn on the built-in `paper` scene, run the paper's three tasks, write figures
#   make test   the whole test suite (CI runs exactly this)
# Each creates and uses the local virtual environment .venv by itself.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed

.PHONY: demo test test-fast bench serve bench-service docker-check clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/planshift demo --out out

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP)
	$(BIN)/python bench/sim_throughput.py

serve: $(STAMP)
	$(BIN)/planshift serve --host 127.0.0.1 --port 8000 --data-dir data

bench-service: $(STAMP)
	$(BIN)/python bench/service_load.py

docker-check:
	docker/check.sh

clean:
	rm -rf $(VENV) out .pytest_cache
