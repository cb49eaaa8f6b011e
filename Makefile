# make test: create .venv if missing, install the project with its test extras and the domains extra (rddlrepository:
#            the IPPC 2014/2018 tests need it), lint, then run pytest under an outer timeout.
# make lint: ruff (style, imports, bugbear, pyupgrade) over the repository and mypy over planner/, server/, client/.
# make demo: the main job on the shipped data.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TEST_TIMEOUT ?= 4500
PYTEST_ARGS ?=

.PHONY: test lint demo bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,domains]'
	touch $@

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

test: lint
	@rc=0; timeout --kill-after=30 $(TEST_TIMEOUT) $(PY) -m pytest $(PYTEST_ARGS) || rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests"; rc=0; fi; exit $$rc

demo: $(VENV)/.installed
	$(VENV)/bin/ippc demo

bench: $(VENV)/.installed
	$(PY) bench/compile.py

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .ruff_cache
