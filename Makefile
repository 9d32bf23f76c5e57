# tandem: set-up, the main job and the tests. Everything installs into .venv from
# the pinned versions in requirements.lock, so a fresh clone needs only python3 (>= 3.11).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.tandem-installed

.PHONY: demo test test-fast bench lock clean

$(STAMP): pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -r requirements.lock
	$(BIN)/pip install --quiet --disable-pip-version-check --no-deps -e .
	$(BIN)/python -m clients.robot.pinocchio_graph
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/tandem run rectangle

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "not slow and not multiprocess"

bench: $(STAMP)
	$(BIN)/tandem bench plant

# Re-pin after changing dependencies: writes the exact versions now installed.
lock:
	$(BIN)/pip freeze --exclude-editable | grep -v '^tandem' > requirements.lock

clean:
	rm -rf $(VENV) build *.egg-info
