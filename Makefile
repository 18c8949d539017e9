# The README's commands. Each runs the full set-up first (idempotent).
PY ?= python3

.PHONY: setup demo test bench sanitize

setup:
	bash scripts/setup.sh

# OMP_WAIT_POLICY: torch's OpenMP workers sleep at once instead of spinning on the render's cores
# (README: In the torch ecosystem); a value of your own is kept
demo: setup
	OMP_WAIT_POLICY=$${OMP_WAIT_POLICY:-PASSIVE} $(PY) examples/pose_fit.py

test: setup
	$(PY) -m pytest -q

bench: setup
	TORCHIGD_BENCH=1 bash scripts/setup.sh
	$(PY) benchmarks/run_all.py
