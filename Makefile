# The two commands of the README: `make run` and `make test`.
# Each creates .venv when it is missing, installs the pinned dependencies and this package
# (editable) once, and re-installs only when requirements, constraints or packaging change.

SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.estimator-installed
# The README's executables. setup.cfg sends the editable install's scripts to lib/estimator
# (the layout of ros2 run and colcon); tools/venv_scripts.py puts wrappers into bin as well.
SCRIPTS := $(VENV)/bin/estimator $(VENV)/bin/attitude_estimator

# DDS stays on this machine: no multicast onto the network, and a domain id of our own.
# Unless ROS_DOMAIN_ID is set, each make run picks one in 1..100, so that two runs on the
# same machine (LOCALHOST discovery still connects processes of one domain) do not cross-talk.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
ifeq ($(origin ROS_DOMAIN_ID), undefined)
ROS_DOMAIN_ID := $(shell echo $$((RANDOM % 100 + 1)))
endif
export ROS_DOMAIN_ID

SPEED ?= 1.0
BAG ?= bags/auv_waves
# The bag's own parameter file (config/<bag name>.yaml) when there is one, else the defaults.
PARAMS ?= $(or $(wildcard config/$(notdir $(BAG:%/=%)).yaml),config/estimator.yaml)

.PHONY: run test venv clean

venv: $(STAMP) $(SCRIPTS)

# requirements-cluster.txt (Ray, the optional cluster extra) is installed too: the tests of
# the Ray executor need it.
$(STAMP): requirements.txt requirements-cluster.txt constraints.txt setup.py setup.cfg \
		package.xml estimator/filter/_kernel.c estimator/filter/_lanes.h \
		estimator/filter/layout.h
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt \
		-r requirements-cluster.txt -c constraints.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $@

$(SCRIPTS): $(STAMP) tools/venv_scripts.py
	$(PY) tools/venv_scripts.py estimator $(VENV)/bin

run: venv
	$(PY) -m estimator.demo --bag $(BAG) --params-file $(PARAMS) --speed $(SPEED)

test: venv
	$(PY) -m pytest -q $(PYTEST_ARGS)

clean:
	rm -rf build install log .pytest_cache
