"""Deployment files stay consistent with the code: compose.yaml validates, configs load in a real router."""

from __future__ import annotations

import json
import tomllib

import jsonschema
import pytest
import yaml

from support import ROOT, free_port

SCRIPTS = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


COMPOSE_SCHEMA = ROOT / "tests" / "schemas" / "compose-spec" / "compose-spec.json"


def compose_errors(document) -> list[str]:
    """Where a compose document breaks the Compose Specification's JSON Schema (empty: valid)."""
    validator = jsonschema.Draft7Validator(json.loads(COMPOSE_SCHEMA.read_text()))
    return [f"{'/'.join(map(str, e.absolute_path)) or '(top)'}: {e.message}" for e in validator.iter_errors(document)]


def test_compose_file_is_valid_and_uses_real_scripts():
    document = yaml.safe_load((ROOT / "compose.yaml").read_text())
    assert compose_errors(document) == []
    text = json.dumps(document)
    for script in ("d2s2-router", "device-sim", "imu-reader", "compass-reader", "gps-reader", "fusion", "recorder",
                   "bft", "gpx-exporter"):
        assert script in SCRIPTS
        assert script in text


def test_the_compose_check_refuses_a_broken_file():
    document = yaml.safe_load((ROOT / "compose.yaml").read_text())
    service = next(iter(document["services"].values()))
    service["restart_policy"] = "always"          # not a compose key
    service["depends_on"] = 5
    errors = compose_errors(document)
    assert any("restart_policy" in e for e in errors) and any("depends_on" in e for e in errors)


def test_every_script_has_a_module_folder():
    for script in SCRIPTS:
        module = (ROOT / "simulator") if script == "device-sim" else ROOT / "services" / script.replace("-", "_")
        if script == "d2s2-router":
            module = ROOT / "services" / "router"
        assert (module / "__main__.py").exists(), script


@pytest.mark.parametrize("config", ["router-cim.json5", "router-station.json5"])
def test_router_configs_start_a_real_router(procs, config):
    proc = procs.module("services.router", "--config", str(ROOT / "config" / config),
                        "--listen", f"tcp/127.0.0.1:{free_port()}")
    line = proc.wait_line("listening on", timeout=20)
    assert "tcp/127.0.0.1" in line


def test_both_cim_router_configs_throttle_the_radio_the_same_way():
    import zenoh

    def downsampling(path):
        return json.loads(zenoh.Config.from_file(str(path)).get_json("downsampling"))

    plain = downsampling(ROOT / "config" / "router-cim.json5")
    assert plain and plain == downsampling(ROOT / "config" / "tls" / "router-cim-tls.json5")
    rules = {rule["key_expr"]: rule["freq"] for item in plain for rule in item["rules"]}
    assert len(rules) == sum(len(item["rules"]) for item in plain)
    # a wildcard rule shares one timer among its keys: only blocking rules (freq 0) may use one
    assert all(freq == 0.0 for key, freq in rules.items() if key.endswith("/**"))
    assert rules["d2s2/*/raw/**"] == rules["d2s2/*/sensor/**"] == 0.0
