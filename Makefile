# Two commands from a fresh clone:
#   make run    set up .venv when missing, then the default DAG (`All`) on the embedded world
#   make test   set up .venv when missing, then the tests
# The set-up is the README's "Set up" block; .ci/run runs the same commands.

VENV    ?= .venv
WORKERS ?= 2
# extra arguments, e.g. `make run ARGS="--TrainSpeaker-iterations 400"` or `make test ARGS=--runslow`
ARGS    ?=

.PHONY: run test setup

run: $(VENV)/bin/luigi
	$(VENV)/bin/luigi --module tasks All --local-scheduler --workers $(WORKERS) $(ARGS)

# pytest exits 5 when it collects no tests: that is a failure too, and says so
test: $(VENV)/bin/pytest
	@$(VENV)/bin/pytest -q $(ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; fi; exit $$rc

setup: $(VENV)/bin/luigi $(VENV)/bin/pytest

# Created only when missing (no prerequisites): an existing environment is used as it is.
$(VENV)/bin/luigi $(VENV)/bin/pytest:
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install -e ".[test]"
