# The two commands of the README: `make demo` (the main job on the default scene) and `make test`.
# Both create .venv from the pinned requirements by themselves; a second run installs nothing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench sample-session clean

DEPS := $(VENV)/.deps-installed
SOURCES := $(shell find soft_tissue_sim msgs_util haptic_bridge haptic_anatomy config launch -type f \
                 -not -path '*/__pycache__/*' 2>/dev/null)

# requirements.txt includes requirements-libraries.txt (-r): a change of either reinstalls.
$(DEPS): requirements.txt requirements-libraries.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check -r requirements.txt
	touch $(DEPS)

# A regular (not editable) install: pip puts the console scripts in .venv/bin, where setup.cfg's
# ament layout (lib/haptic_anatomy, for `ros2 run`) would otherwise send an editable install.
$(STAMP): $(DEPS) setup.py setup.cfg package.xml LICENSE $(wildcard resource/* bags/*) $(SOURCES)
	$(BIN)/python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation \
	    --force-reinstall .
	rm -rf build haptic_anatomy.egg-info
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/haptic-anatomy demo

test: $(STAMP)
	$(BIN)/python -m pytest -q test

bench: $(STAMP)
	for b in build physics collision convert latency sessions oscillation; do \
		$(BIN)/python bench/$$b.py; done

# bags/sample_session.mcap, recorded anew from a short demo (after a change of the physics or of
# the model builder, whose forces it then no longer reproduces: test/test_resimulate.py says so).
sample-session: $(STAMP)
	rm -rf $(VENV)/sample && $(BIN)/haptic-anatomy demo --duration 3 --record $(VENV)/sample
	mv $(VENV)/sample/session_*.mcap bags/sample_session.mcap && rm -rf $(VENV)/sample

clean:
	rm -rf $(VENV) build install log *.egg-info
