# Two commands: `make demo` and `make test`. Both create .venv (if absent) and install the
# project with the pinned constraints first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
BROWSER_STAMP := $(VENV)/.browser-stamp
GL_STAMP := $(VENV)/.gl-stamp
DEMO_OUT := out/demo

.PHONY: setup demo test lint lock clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[dev,learn,cluster,warp]'
	touch $(STAMP)

# The main job on a bundled assembly: every stage, the motions, the validator, a summary.
demo: setup
	$(VENV)/bin/assemblyopt plan bundled:shelf_frame --out $(DEMO_OUT) --jobs 2

# Debian's Chromium for the viewer tests (headless, no network at test time). Where it
# cannot be installed (no root, no apt) the browser tests are skipped and say why.
$(BROWSER_STAMP): | $(STAMP)
	@command -v chromium >/dev/null 2>&1 || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo "sudo -n" ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium chromium-driver >/dev/null; \
	} || echo "note: chromium could not be installed; the browser tests will be skipped"
	touch $@

# Mesa's EGL for offscreen rendering (the simulation's wrist cameras, MUJOCO_GL=egl):
# software rasterising where there is no GPU. Where it cannot be installed the camera
# tests are skipped and say why.
$(GL_STAMP): | $(STAMP)
	@ldconfig -p 2>/dev/null | grep -q libEGL_mesa || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo "sudo -n" ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 >/dev/null; \
	} || echo "note: Mesa EGL could not be installed; the camera tests will be skipped"
	touch $@

# two workers (the machines have 2 cores), each test file on one worker so that its
# module fixtures are built once
test: setup $(BROWSER_STAMP) $(GL_STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile

lint: setup
	$(VENV)/bin/ruff check assemblyopt formulations solvers tests experiments
	$(VENV)/bin/ruff format --check assemblyopt formulations solvers tests experiments

# Re-resolve the lock file in a throw-away venv (needs network; not used by demo/test).
lock:
	rm -rf /tmp/assemblyopt-lock && $(PYTHON) -m venv /tmp/assemblyopt-lock
	/tmp/assemblyopt-lock/bin/pip install --quiet -e '.[dev,learn,cluster,warp]'
	/tmp/assemblyopt-lock/bin/pip freeze --exclude-editable > constraints.txt.new
	@echo "review constraints.txt.new, then move it over constraints.txt"

clean:
	rm -rf $(VENV) out build *.egg-info
