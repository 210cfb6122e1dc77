# Two entry points (README quickstart): `make demo` runs the main job (quick evaluation of the shipped CMRL
# policy), `make test` the test suite.
# Both create or reuse .venv/ and install what they need; a stamp skips the install when nothing changed.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test lint setup bench clean browser

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	# CPU torch first: a bare `torch` requirement would pull a multi-GB CUDA build.
	$(VENV)/bin/python -m pip install --quiet "torch==2.13.0"
	$(VENV)/bin/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cmrl eval --policy policies/cmrl --protocol quick --out out/quick-cmrl

# Debian's Chromium for the dashboard's browser test (skipped, with a note, where it cannot be installed).
browser:
	@command -v chromium >/dev/null 2>&1 || { SUDO=$$( [ "$$(id -u)" = 0 ] || echo "sudo -n" ); \
	  ( $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq chromium ) >/dev/null 2>&1 \
	  || echo "chromium could not be installed: the dashboard browser test will be skipped"; }

# Lint (ruff, the rule set in pyproject.toml) runs first: a lint error fails the test command.
lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: $(STAMP) browser lint
	$(VENV)/bin/python -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/cmrl bench sim --envs 512 --profile cpu --preset nominal

clean:
	rm -rf out build *.egg-info
