# The README's commands. Each runs the full set-up first (idempotent).
PY ?= python3

.PHONY: setup demo test bench sanitize

setup:
	bash scripts/setup.sh

demo: setup
	$(PY) examples/pose_fit.py

test: setup
	$(PY) -m pytest -q

bench: setup
	TORCHIGD_BENCH=1 bash scripts/setup.sh
	$(PY) benchmarks/run_all.py
