"""Deployment files stay consistent with the code: compose.yaml validates, configs load in a real router."""

from __future__ import annotations

import json
import re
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
    services = document["services"]
    # one service per console script, named as the script (fusion twice: fused and ins)
    for script in ("d2s2-router", "device-sim", "imu-reader", "compass-reader", "gps-reader", "fusion", "recorder",
                   "bft", "gpx-exporter", "pass-monitor"):
        assert script in SCRIPTS and script in services, script
    assert "fusion-ins" in services
    for name, svc in services.items():
        assert svc["command"][0] in SCRIPTS, (name, svc["command"])
        assert svc["image"] == "d2s2-nav:latest"      # one image


def _env_default(value: str) -> str:
    """``${NAME:-default}`` -> default (what the service gets when the variable is not set)."""
    m = re.fullmatch(r"\$\{\w+:-(.*)\}", value)
    return m.group(1) if m else value


def test_compose_profiles_cim_station_sim():
    document = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = document["services"]
    by_profile: dict[str, set[str]] = {}
    for name, svc in services.items():
        for profile in svc.get("profiles", []):
            by_profile.setdefault(profile, set()).add(name)
    cim = {"d2s2-router", "imu-reader", "compass-reader", "gps-reader", "fusion", "fusion-ins", "pass-monitor",
           "recorder"}
    assert by_profile["cim"] == cim
    assert by_profile["sim"] == cim | {"device-sim"}
    assert by_profile["station"] == {"d2s2-router-station", "bft", "recorder-station", "gpx-exporter"}
    # the CIM's services talk to the CIM's router, the station's to the station's, each on its
    # router's own network over loopback: the radio rules apply to every link but loopback
    for routed, names in (("d2s2-router", cim - {"d2s2-router"}),
                          ("d2s2-router-station", by_profile["station"] - {"d2s2-router-station"})):
        for name in names:
            assert services[name]["network_mode"] == f"service:{routed}", name
            assert services[name]["environment"]["D2S2_CONNECT"] == "tcp/127.0.0.1:7447", name
            assert "ports" not in services[name], name       # published on the router's container
    assert "8080:8080" in services["d2s2-router-station"]["ports"]
    cmd = services["d2s2-router"]["command"]
    assert _env_default(cmd[cmd.index("--connect") + 1]) == "tcp/d2s2-router-station:7447"
    assert (ROOT / _env_default(cmd[cmd.index("--config") + 1])).is_file()
    # the CIM's services take their credentials from the environment when a secured station wants them
    assert all(_env_default(services[name]["environment"]["D2S2_ZENOH_CONFIG"]) == ""
               for name in cim - {"d2s2-router", "device-sim"})
    # sim: device-sim serves imu, compass, gps on consecutive TCP ports and each reader opens its own
    serve = services["device-sim"]["command"]
    base = int(serve[serve.index("--serve") + 1].rsplit(":", 1)[1])
    for k, dev in enumerate(("imu", "compass", "gps")):
        cmd = services[f"{dev}-reader"]["command"]
        assert _env_default(cmd[cmd.index("--port") + 1]) == f"socket://device-sim:{base + k}", dev
        assert services[f"{dev}-reader"]["depends_on"]["device-sim"]["required"] is False
        # cim: the real serial device comes in through a variable (never hard-coded)
        assert services[f"{dev}-reader"]["devices"][0].startswith(f"${{D2S2_{dev.upper()}_DEV:-")


def test_the_image_holds_every_package_the_project_installs():
    """The Dockerfile copies each top-level package that pyproject.toml installs: one left out is a
    service that dies at its first import, in every container."""
    import tomllib

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = {p.rstrip("*") for p in include}
    copied = {line.split()[1] for line in (ROOT / "Dockerfile").read_text().splitlines() if line.startswith("COPY ")}
    assert packages <= copied, packages - copied
    for package in packages:
        assert (ROOT / package / "__init__.py").exists(), package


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


@pytest.mark.parametrize("config", ["router-cim.json5", "router-cim-wideband.json5", "router-station.json5"])
def test_router_configs_start_a_real_router(procs, config, tmp_path):
    # ``--listen`` replaces the config's own endpoint (7447, which another test or a local router may hold):
    # the router binds only the free port it is given
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = procs.module("services.router", "--config", str(ROOT / "config" / config), "--listen", endpoint)
    line = proc.wait_line("listening on", timeout=20)
    assert line.endswith(f"listening on {endpoint}"), line


@pytest.mark.parametrize("config", ["router-cim.json5", "router-cim-wideband.json5", "tls/router-cim-tls.json5",
                                    "acl/router-cim-acl.json5"])
def test_cim_router_configs_send_alerts_first_and_never_throttle_them(config):
    """Man-down alerts cross the radio at real-time priority and no downsampling rule holds them back."""
    import zenoh

    conf = zenoh.Config.from_file(str(ROOT / "config" / config))
    qos = json.loads(conf.get_json("qos/network"))
    first = [item for item in qos if "d2s2/*/alert" in (item.get("key_exprs") or [])]
    assert first and first[0]["overwrite"]["priority"] == "real_time" and first[0]["overwrite"]["express"]
    assert qos.index(first[0]) == 0
    rules = [rule for item in json.loads(conf.get_json("downsampling")) for rule in item["rules"]]
    alert = zenoh.KeyExpr("d2s2/unit1/alert")
    assert not [rule for rule in rules if zenoh.KeyExpr(rule["key_expr"]).intersects(alert)]


@pytest.mark.parametrize("config", ["router-cim.json5", "router-cim-wideband.json5", "tls/router-cim-tls.json5",
                                    "acl/router-cim-acl.json5"])
def test_every_cim_service_health_is_throttled_on_the_radio(config):
    """A CIM service whose 1 Hz Health had no rule would cross at full rate (pass-monitor's once took
    a quarter of the radio budget): every service of compose's CIM profile has one."""
    import zenoh

    document = yaml.safe_load((ROOT / "compose.yaml").read_text())
    cim = {name for name, svc in document["services"].items() if "cim" in svc.get("profiles", [])} - {"d2s2-router"}
    conf = zenoh.Config.from_file(str(ROOT / "config" / config))
    rules = {rule["key_expr"]: rule["freq"] for item in json.loads(conf.get_json("downsampling")) for rule in item["rules"]}
    missing = [name for name in sorted(cim) if f"d2s2/*/health/{name}" not in rules]
    assert not missing, missing


def test_every_cim_router_config_throttles_the_radio_the_same_way():
    import zenoh

    def downsampling(path):
        return json.loads(zenoh.Config.from_file(str(path)).get_json("downsampling"))

    plain = downsampling(ROOT / "config" / "router-cim.json5")
    assert plain and plain == downsampling(ROOT / "config" / "tls" / "router-cim-tls.json5")
    assert plain == downsampling(ROOT / "config" / "acl" / "router-cim-acl.json5")
    rules = {rule["key_expr"]: rule["freq"] for item in plain for rule in item["rules"]}
    assert len(rules) == sum(len(item["rules"]) for item in plain)
    # a wildcard rule shares one timer among its keys: only blocking rules (freq 0) may use one
    assert all(freq == 0.0 for key, freq in rules.items() if key.endswith("/**"))
    assert rules["d2s2/*/raw/**"] == rules["d2s2/*/sensor/**"] == 0.0


@pytest.mark.timeout(300)
def test_a_built_wheel_holds_every_data_file_the_packages_read(tmp_path):
    """`pip install .` (the image's install, not make's editable one) carries the fusion's device
    profiles and the simulator's scenarios: every file in a package that is not Python."""
    import shutil
    import subprocess
    import tomllib
    import zipfile

    from support import PYTHON

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    data = set()
    for package in (p.rstrip("*") for p in include):
        shutil.copytree(ROOT / package, src / package, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        data |= {str(f.relative_to(src)) for f in (src / package).rglob("*") if f.is_file() and f.suffix != ".py"}
    assert any(d.startswith("services/fusion/profiles/") for d in data)
    proc = subprocess.run([PYTHON, "-m", "pip", "wheel", ".", "--no-deps", "-q", "-w", str(tmp_path / "dist")],
                          cwd=src, capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    assert data <= set(zipfile.ZipFile(wheel).namelist()), data - set(zipfile.ZipFile(wheel).namelist())


def test_the_command_lines_endpoints_replace_the_configs():
    """The shipped configs say where a router runs by default (7447, the station's name); a deployment's
    --listen and --connect say where this one runs, in their place (a second router on one host, a
    backup station), and the file's stand only when none is given."""
    import json

    from services.router.cli import build_config, parse_args

    tls = str(ROOT / "config" / "tls" / "router-cim-tls.json5")

    def endpoints(*argv):
        conf = build_config(parse_args(list(argv)))
        return [json.loads(conf.get_json(f"{kind}/endpoints")) for kind in ("listen", "connect")]

    listen, connect = endpoints("--config", tls)
    assert listen and connect == ["tls/station:7448"]
    assert endpoints("--config", tls, "--listen", "tcp/127.0.0.1:7450", "--connect", "tls/10.0.0.2:7448") == \
        [["tcp/127.0.0.1:7450"], ["tls/10.0.0.2:7448"]]
    assert endpoints("--config", tls, "--connect", "tls/10.0.0.2:7448")[0] == listen
