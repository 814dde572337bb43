# TrajDiffuser -- the README's two set-up commands are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PIP_FLAGS := --disable-pip-version-check -q

.PHONY: install demo test bench clean

install: $(STAMP)

# Re-installs when the dependency list or the pinned versions change.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install $(PIP_FLAGS) -c constraints.txt -e '.[test,cluster]'
	@# compile the numba discretization kernels once (cached beside the source, ~10 s)
	$(PY) -c "from trajdiffuser.demo import DEFAULT_PROBLEM as p; from trajdiffuser.optimizer import solve; solve(p)" >/dev/null
	@touch $(STAMP)

demo: install
	$(VENV)/bin/trajdiffuser demo --out out/demo

test: install
	$(PY) -m pytest -q

bench: install
	$(VENV)/bin/trajdiffuser bench solve --n 50 --seed 0

clean:
	rm -rf $(VENV) out .pytest_cache
