# Two entry points (README Quick start): `make run` (demo) and `make test` (the suite).
# Both create the environment first; re-running is cheap once .venv is complete.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
# The tested torch pair; pinned here so no resolver pulls another build.
TORCH  := torch==2.14.1 torchvision==0.29.1

.PHONY: setup run test test-fast lint browser-deps docs clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@if [ "$$(id -u)" = 0 ] && ! ldconfig -p | grep -q libusb-1.0.so.0; then \
	  echo "installing system package libusb-1.0-0 (needed by open3d)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; fi
	@if ! $(PYTHON) -c 'import ensurepip, venv' 2>/dev/null && [ "$$(id -u)" = 0 ]; then \
	  echo "installing python3-venv (Debian's Python ships venv separately)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null; fi
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $@

# Chromium + chromedriver for the real-browser viewer test (skipped when they are absent).
browser-deps:
	@if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then :; \
	elif [ "$$(id -u)" = 0 ]; then echo "installing chromium + chromium-driver for the browser test"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null; \
	else echo "not root: chromium not installed, the browser test will skip"; fi

run: setup
	$(BIN)/tsmap run synthetic --viewer save

test: setup browser-deps
	$(BIN)/python -m pytest -q

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

lint: setup
	$(BIN)/ruff check .

# The docs site (mkdocs.yml, docs/) into site/; --strict turns every warning (a broken link,
# a nav entry without its page) into a failure. Installs the `docs` extra into .venv if missing.
docs: setup
	@$(BIN)/python -c 'import mkdocs, material' 2>/dev/null || $(BIN)/python -m pip install -q -e '.[docs]'
	$(BIN)/mkdocs build --strict --site-dir site

clean:
	rm -rf $(VENV) .pytest_cache
