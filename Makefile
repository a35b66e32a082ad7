# The README's two commands: `make train` and `make test`. Both set up .venv on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
TORCH  ?= torch==2.13.0
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.sgpo-installed

.PHONY: venv train test bench lint clean safety-gymnasium

venv: $(STAMP)

# torch first (the pinned CPU build; override with e.g. `make TORCH=torch`), then the package and its dev extras.
# A download cut off part-way is tried again: pip's own retries per request, and the whole install up to 3 times.
PIP_INSTALL := $(PY) -m pip install --retries 10 --timeout 60
define pip_install
	for try in 1 2 3; do $(PIP_INSTALL) $(1) && break; test $$try -lt 3 || exit 1; \
	  echo "pip install failed (try $$try of 3); trying again in 10 s" >&2; sleep 10; done
endef
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(call pip_install,"$(TORCH)")
	$(call pip_install,-e ".[dev]")
	touch $(STAMP)

# The default job (SGPO on PointGoal, 300k env steps, seed 0) in runs/demo, ending with a printed summary. Run again,
# it resumes runs/demo: an interrupted job continues exactly, a finished one prints its summary. TRAIN_ARGS adds
# arguments to a new job (e.g. TRAIN_ARGS="--seed 1 --set run_name=demo1").
DEMO   := runs/demo
train: $(STAMP)
	$(PY) -m sgpo_diff.train $(if $(wildcard $(DEMO)/checkpoints/last.pt),--resume $(DEMO),--set run_name=demo $(TRAIN_ARGS))

# The suite on PYTEST_WORKERS processes (pytest-xdist; each test module stays on one worker, so its module-scoped
# fixtures are built once; the modules go out in the order tests/conftest.py gives them, the longest first).
# PYTEST_WORKERS=0 runs it in this process.
PYTEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q tests $(if $(filter 0,$(PYTEST_WORKERS)),,-n $(PYTEST_WORKERS) --dist loadscope --no-loadscope-reorder)

bench: $(STAMP)
	$(PY) -m sgpo_diff.bench all

# The Safety-Gymnasium worker: .venv-safety-gymnasium/ (Python 3.10, safety-gymnasium 1.0.0), for the
# sgpo_diff/Safety*Goal1-v0 envs; `--python PATH` of the module command picks the interpreter.
safety-gymnasium: $(STAMP)
	$(PY) -m sgpo_diff.safety_gymnasium install

lint: $(STAMP)
	$(PY) -m ruff check sgpo_diff envs_bullet tests

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
