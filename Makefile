# GEM for ROS 2 — set-up, build, tests and demo on a plain Debian/CPython 3.11 machine.
#   make setup   create .venv, install the pinned dependencies, build gem_msgs + gem_ros (idempotent)
#   make test    set-up, then the whole test suite
#   make demo    set-up, then the end-to-end demo into out/demo/
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= python3
VENV := .venv
ROOT := $(abspath .)
VPREFIX := $(ROOT)/$(VENV)
PY := $(VPREFIX)/bin/python
SITE := $(VENV)/lib/python3.11/site-packages
STAMPS := $(VENV)/.stamps
PYTEST_ARGS ?=
# Parallel test processes of the fast tier (pytest-xdist; each module's tests stay on one worker, which shares
# the module's node; each worker gets cores / workers torch threads, at least one: tests/conftest.py). 0 = one
# process. Three on two cores: much of the suite waits on ROS processes and DDS, so a third worker fills the gaps
# (measured on the 2-core AVX2-only AMD EPYC: 285 s of tests with two workers, 258 s with three).
TEST_WORKERS ?= 3

MSG_FILES := $(wildcard msg_defs/msg/*.msg msg_defs/srv/*.srv vendor/*/msg/*.msg) msg_defs/CMakeLists.txt msg_defs/package.xml
KERNEL_SOURCES := $(wildcard gem_core/kernels/*.cpp gem_core/kernels/*.py)

.PHONY: help setup build kernels sample test test-slow demo bench lock clean

help:
	@echo "make setup | make test | make test-slow | make demo | make bench | make clean"

setup: $(STAMPS)/deps $(STAMPS)/build $(STAMPS)/kernels

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

# Dependencies (requirements.in) pinned to the versions of requirements.lock (a constraints file: it also
# lists the dists that the ROS wheels carry inside them, which pip cannot install on their own), then the
# wheels' build-farm paths rewritten for CMake.
$(STAMPS)/deps: requirements.in requirements.lock | $(VENV)/bin/python
	$(PY) -m pip install -qq --disable-pip-version-check --no-compile -r requirements.in -c requirements.lock
	$(PY) tools/fix_ros_cmake_paths.py $(VPREFIX)
	@mkdir -p $(STAMPS) && touch $@

# gem_msgs (ament_cmake) and gem_ros (ament_python) built by colcon straight into the venv prefix, so the
# venv holds share/ament_index/.../gem_ros and lib/gem_ros/gem_node like any ROS install prefix.
# vendor/ holds tf2_msgs (TFMessage), which PyPI lacks; a full ROS install has its own and skips vendor/.
# models/*.pt|md: the shipped model, installed to share/gem_ros/models (setup.py data_files).
$(STAMPS)/build: $(STAMPS)/deps $(MSG_FILES) setup.py setup.cfg package.xml resource/gem_ros $(wildcard models/*.pt models/*.md)
	AMENT_PREFIX_PATH=$(VPREFIX) CMAKE_PREFIX_PATH=$(VPREFIX) $(VPREFIX)/bin/colcon --log-base build/log build \
	  --base-paths . msg_defs vendor --merge-install --install-base $(VPREFIX) --build-base build/colcon \
	  --symlink-install --event-handlers console_direct- \
	  --cmake-args -DBUILD_TESTING=OFF -DPython3_EXECUTABLE=$(PY)
	@# colcon's develop-mode hook only reaches PYTHONPATH when its setup file is sourced; a .pth makes the
	@# venv's interpreter see gem_core / gem_ros / bags without sourcing anything.
	echo "$(ROOT)/build/colcon/gem_ros" > $(SITE)/gem_ros_develop.pth
	@mkdir -p $(STAMPS) && touch $@

# The fused C++/OpenMP splat kernel, compiled once into .build/torch_extensions. It needs torch only, so it
# compiles while colcon builds (make -j2, as `make test` and `make demo` run their set-up).
$(STAMPS)/kernels: $(STAMPS)/deps $(KERNEL_SOURCES)
	@if [ -f gem_core/kernels/build.py ]; then $(PY) -m gem_core.kernels.build; fi
	@mkdir -p $(STAMPS) && touch $@

build: $(STAMPS)/build

kernels: $(STAMPS)/kernels

# The sample bag (one synthetic scene, regenerated deterministically; not committed).
SAMPLE_BAG := bags/sample/synth_sample
$(SAMPLE_BAG)/metadata.yaml: $(STAMPS)/deps bags/make_sample.py bags/convert_nuscenes.py bags/bag_writer.py
	$(PY) -m bags.make_sample --out $(SAMPLE_BAG)

sample: $(SAMPLE_BAG)/metadata.yaml

# The fast tier (what CI runs): no test over 60 s, the whole run within minutes on 2 cores (setup.cfg's addopts
# leave the slow tier out). test-slow: only the slow tier (long learning runs, PAPER-size passes).
test:
	$(MAKE) --no-print-directory -j2 setup sample
	source ./env.sh && python -m pytest -q -p no:cacheprovider --durations=15 -n $(TEST_WORKERS) --dist loadscope $(PYTEST_ARGS) tests

test-slow:
	$(MAKE) --no-print-directory -j2 setup sample
	source ./env.sh && python -m pytest -q -p no:cacheprovider --durations=15 -m slow $(PYTEST_ARGS) tests

# gem_node + gem-replay of the sample bag + the query service -> pictures and metrics in out/demo/ (~1 min).
# To refresh the README's pictures after changing the shipped model:
#   source ./env.sh && python -m gem_tools.demo --out out/demo --publish-images docs/images
demo:
	$(MAKE) --no-print-directory -j2 setup sample
	source ./env.sh && python -m gem_tools.demo --out out/demo

bench: setup
	source ./env.sh && python bench/splat.py && python bench/model.py

# Re-pin requirements.lock from the current venv (after changing requirements.in and installing it).
lock:
	( echo "# Generated from requirements.in by: make lock  (pip freeze of a working .venv). Do not edit by hand."; \
	  $(PY) -m pip freeze --all --exclude-editable | grep -vE '^(pip|gem.ros|gem_msgs|tf2_msgs)==' | sed 's/^torch==\(.*\)+cpu$$/torch==\1/' ) > requirements.lock

clean:
	rm -rf $(VENV) build install log .build
