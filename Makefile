# d2s2-nav: `make demo` runs the main job on simulated devices, `make test` runs the tests.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stamp-install

.PHONY: demo test bench install clean system-deps

install: $(STAMP)

$(STAMP): pyproject.toml
	@$(PY) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "d2s2-nav needs Python >= 3.11 (found " + sys.version.split()[0] + "); set PY=python3.11")'
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check -e '.[test]'
	@touch $@

demo: $(STAMP)
	$(BIN)/python -m tools.demo

# What only Debian has, installed when missing (as root, with apt): `ip` (iproute2) for the two-host
# tests, Chromium and its driver for the tests that open a page in a real browser, gpsd for the
# gps-reader's gpsd mode against the real daemon, systemd-analyze (systemd) to verify the unit files.
SYSTEM_PKGS = $(if $(shell command -v ip),,iproute2) \
              $(if $(shell command -v chromium),,chromium) $(if $(shell command -v chromedriver),,chromium-driver) \
              $(if $(wildcard /usr/sbin/gpsd),,gpsd) $(if $(shell command -v systemd-analyze),,systemd)
system-deps:
	@[ -z "$(strip $(SYSTEM_PKGS))" ] || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 \
	  && echo "installing $(strip $(SYSTEM_PKGS))" && apt-get update -qq \
	  && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(SYSTEM_PKGS) >/dev/null; } || true

# Four workers: most tests wait on real processes, routers and pseudo-terminals, not on the CPU.
test: $(STAMP) system-deps
	$(BIN)/python -m pytest -q -n 4

bench: $(STAMP)
	$(BIN)/python -m bench.run

clean:
	rm -rf $(VENV) out bench/out .pytest_cache .hypothesis
