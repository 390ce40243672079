# Two commands do all set-up on a fresh machine: `make demo` and `make test`; `make check` is the edit-test loop.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
STORE ?= runs/toy

# The tests that need no simulator (ManiSkill), Ray cluster, database or object-store server, or browser: spec,
# cells, statistics, views on synthetic stores, the store, planning, the toy's PPO in-process,
# packaging and the docker files: ~45 s on 2 idle cores, ~90 s while other work loads them. test_tables,
# test_verdict and test_figures need none of those either but add ~30 s, ~20 s and ~26 s (idle), which on a loaded
# machine takes it past 2 minutes; `make test` runs them with everything else.
CHECK_TESTS := tests/test_spec.py tests/test_stats.py tests/test_views.py tests/test_store.py tests/test_plan.py \
	tests/test_workers.py tests/test_packaging.py tests/test_docker.py tests/test_evidence.py tests/test_manifold.py \
	tests/test_selection.py

.PHONY: install demo check lint test bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	# torch and torchvision first, pinned: this machine keeps those wheels on disk.
	$(BIN)/pip install --quiet --disable-pip-version-check torch==2.14.1 torchvision==0.29.1
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]'
	# SAPIEN needs a Vulkan device even for state observations (Mesa >= 24.3 lavapipe on CPU machines).
	scripts/ensure_vulkan.sh $(BIN)/python
	# The report test opens the HTML bundle in headless Chromium (Debian's package).
	scripts/ensure_chromium.sh
	# The ledger tests start a throwaway PostgreSQL on 127.0.0.1 (Debian's postgresql-15 binaries).
	scripts/ensure_postgres.sh
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/pgsim run dags/toy.yaml --store $(STORE)
	$(BIN)/pgsim tables --store $(STORE) --only VI,VII
	# Both verdicts: on event success the gate does not credit pg (exit 1 is the finding, not a failure): vanilla's
	# high-impulse exploit enters the goal too. On stable success (goal held over the final 5 steps) it does.
	-$(BIN)/pgsim verdict --store $(STORE) --method pg --metric success_once
	$(BIN)/pgsim verdict --store $(STORE) --method pg --metric stable_success
	$(BIN)/pgsim report --store $(STORE) --out $(STORE)/report.html

lint: install
	$(BIN)/ruff check .

check: lint
	$(BIN)/python -m pytest -q $(CHECK_TESTS)

test: install
	$(BIN)/python -m pytest -q

bench: install
	$(BIN)/python benchmarks/expand_cells.py
	$(BIN)/python benchmarks/shared_pool.py
	$(BIN)/python benchmarks/plan_speed.py
	$(BIN)/python benchmarks/scheduler_vs_tune.py
	$(BIN)/python benchmarks/toy_end_to_end.py
	$(BIN)/python benchmarks/maniskill_speed.py --steps 32768 --episodes 80
	$(BIN)/python benchmarks/smoke_study.py
	$(BIN)/python benchmarks/bootstrap_vs_scipy.py
	$(BIN)/python benchmarks/tables_1m.py
	$(BIN)/python benchmarks/noop_cells_cluster.py
	$(BIN)/python benchmarks/toy_s3_postgres.py
	$(BIN)/python benchmarks/audit_speed.py
	$(BIN)/python benchmarks/visual_reward_cost.py
	$(BIN)/python benchmarks/tables_s3.py
	$(BIN)/python benchmarks/extend_run.py
	$(BIN)/python benchmarks/kernel_pins.py

clean:
	rm -rf $(VENV) runs build dist *.egg-info
