# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -e ".[dev,cluster]"
	touch $(STAMP)

# The library's main job on bundled data (a LASA shape, no download): import → train → one
# refine iteration on the Drake Panda → a recording of the refined policy (Meshcat HTML, plots).
DEMO := out/demo
demo: install
	$(BIN)/gamp-drake import --lasa GShape --plane panda --out $(DEMO)/demos.npz
	MPLBACKEND=Agg $(BIN)/gamp-drake train --demos $(DEMO)/demos.npz --mass 3 --seconds 10 --seed 0 --out $(DEMO)/train
	MPLBACKEND=Agg $(BIN)/gamp-drake refine --model $(DEMO)/train/model.gamp --robot panda --iterations 1 --seed 0 --out $(DEMO)/refine
	MPLBACKEND=Agg $(BIN)/gamp-drake simulate --model $(DEMO)/refine/model.gamp --robot panda --executions 3 --seed 0 --out $(DEMO)/simulate

test: install
	MPLBACKEND=Agg $(BIN)/python -m pytest -q

bench: install
	$(BIN)/python benchmarks/bench_generator.py
	$(BIN)/python benchmarks/bench_gmm.py
	$(BIN)/python benchmarks/bench_drake.py
	$(BIN)/python benchmarks/bench_algorithm2.py --full
	$(BIN)/python benchmarks/bench_painting.py
	$(BIN)/python benchmarks/bench_cold_start.py
	$(BIN)/python benchmarks/bench_parallel.py

clean:
	rm -rf $(VENV) out .pytest_cache
