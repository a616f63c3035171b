# Two commands do all the set-up on a fresh machine:
#   make demo   creates .venv if missing, installs, runs the PyBullet payload walk (video, plots, summary)
#   make test   creates .venv if missing, installs with the test extra, runs pytest on every core (at most 4)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1

.PHONY: demo demo-centroidal demo-quadruped demo-schedule test bench bench-wbc sweep clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/acmpc run configs/pybullet/walk_payload.toml --out out/pybullet_walk_payload
	@echo "video: out/pybullet_walk_payload/video.gif  plots: out/pybullet_walk_payload/*.png  summary: out/pybullet_walk_payload/summary.json"

demo-centroidal: $(VENV)/.installed
	$(VENV)/bin/acmpc run configs/walk_payload.toml --out out/walk_payload
	@echo "plots: out/walk_payload/*.png  summary: out/walk_payload/summary.json"

demo-quadruped: $(VENV)/.installed
	$(VENV)/bin/acmpc run configs/pybullet/laikago_trot_payload.toml --out out/laikago_trot_payload
	@echo "video: out/laikago_trot_payload/video.gif  plots: out/laikago_trot_payload/*.png  summary: out/laikago_trot_payload/summary.json"

demo-schedule: $(VENV)/.installed
	$(VENV)/bin/acmpc run configs/pybullet/walk_schedule.toml --out out/pybullet_walk_schedule
	@echo "video: out/pybullet_walk_schedule/video.gif  plots: out/pybullet_walk_schedule/*.png  summary: out/pybullet_walk_schedule/summary.json"

sweep: $(VENV)/.installed
	$(PY) sims/payload_sweep.py --out out/sweep

# the tests in parallel, one process per core (at most 4); `pytest -q` alone runs them in one process
test: $(VENV)/.installed
	$(PY) -m pytest -q -n auto --maxprocesses=4 --dist worksteal

bench: $(VENV)/.installed
	$(PY) solvers/bench_tick.py

# the PyBullet whole-body QP's call by parts (solve, kinematics, assembly), on calls recorded from short runs,
# replayed with daqp (the default) and quadprog
bench-wbc: $(VENV)/.installed
	$(PY) solvers/bench_wbc.py --solvers daqp,quadprog

clean:
	rm -rf out .pytest_cache
