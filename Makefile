# Two commands do all set-up on a fresh machine: `make demo` and `make test`; `make check` is the edit-test loop.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
STORE ?= runs/toy

# `make check`: the tests that need no simulator, Ray cluster, database or object-store server or browser and are
# quick (the pytest markers sim, cluster, server, browser, slow in pyproject.toml; tests/conftest.py also marks a
# test by the cluster and server fixtures it uses). `make test`: every test, once.
CHECK_MARKS := not (sim or cluster or server or browser or slow or container)

.PHONY: install demo check lint test image bench clean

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
	# pgsim's image is built with Debian's podman (and a debootstrapped base) and tested in containers.
	scripts/ensure_podman.sh
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/pgsim run dags/toy.yaml --store $(STORE)
	$(BIN)/pgsim tables --store $(STORE) --only VI,VII
	# Both verdicts: on event success the gate does not credit pg (exit 1 is the finding, not a failure): vanilla's
	# high-impulse exploit enters the goal too. On stable success (goal held over the final 5 steps) it does.
	-$(BIN)/pgsim verdict --store $(STORE) --method pg --metric success_once
	$(BIN)/pgsim verdict --store $(STORE) --method pg --metric stable_success
	# The toy's claims (claims/toy.yaml): exit 1 if one fails, 3 if one cannot be tested here, shown rather than stopping the demo.
	-$(BIN)/pgsim claims claims/toy.yaml --store $(STORE)
	$(BIN)/pgsim report --store $(STORE) --out $(STORE)/report.html

lint: install
	$(BIN)/ruff check .
	$(BIN)/python scripts/typecheck.py

check: lint
	$(BIN)/python -m pytest -q -m "$(CHECK_MARKS)"

# The container tests (marker container, tests/test_image.py) run where podman can run containers; elsewhere
# `make test` says why and runs the rest.
test: install
	@if why=$$($(BIN)/python scripts/image.py check 2>&1); then \
	  $(BIN)/python -m pytest -q; \
	else \
	  echo "make test: the container tests (marker container) do not run here: $$why"; \
	  $(BIN)/python -m pytest -q -m "not container"; \
	fi

# pgsim's CPU image, built with podman on a Debian base made here when none can be pulled (docker/README.md).
image: install
	$(BIN)/python scripts/image.py build

bench: install
	$(BIN)/python benchmarks/expand_cells.py
	$(BIN)/python benchmarks/shared_pool.py
	$(BIN)/python benchmarks/plan_speed.py
	$(BIN)/python benchmarks/scheduler_vs_tune.py
	$(BIN)/python benchmarks/toy_end_to_end.py
	$(BIN)/python benchmarks/driver_window.py
	$(BIN)/python benchmarks/maniskill_speed.py --steps 32768 --episodes 80
	$(BIN)/python benchmarks/lean_stepper.py
	$(BIN)/python benchmarks/lean_stepper.py --control-mode pd_ee_delta_pos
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
	$(BIN)/python benchmarks/finished_run.py

clean:
	rm -rf $(VENV) runs build dist *.egg-info
