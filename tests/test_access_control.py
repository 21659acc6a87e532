"""The station router's access control, tried by real client processes (tests/acl_probe.py), one per
identity, against the shipped configs: mutual TLS with access by certificate common name
(config/tls/router-station-tls.json5) and user/password (config/acl/router-station-acl.json5).

Each mode runs once per module on one router: every identity's probe gets (or does not get) its
session, then all of them publish, subscribe and query at the same time, so that each denial has
its control in the same run (unit1's spoofed nav for unit2 goes to the very subscription that gets
unit2's own). The table below is the deny matrix of docs/security.md; each row is a test.
"""

from __future__ import annotations

import json
import shutil

import pytest

from access import ACL, TLS, Probes, localise, make_pki, tls_client
from support import Procs, free_port

pytestmark = pytest.mark.timeout(120)

NAV, ALERT, CMD = "nav/fused", "alert", "alert/cmd"
N_NAV, N_ALERT, N_CMD = 20, 3, 5


def k(unit: str, what: str) -> str:
    return f"d2s2/{unit}/{what}"


# What each identity tries. "unit" is the --unit it runs with (its own health and liveliness).
PLANS = {
    "unit1": dict(unit="unit1", plan=[
        "--sub", k("unit1", CMD), "--sub", k("unit2", NAV), "--sub", "d2s2/*/nav/fused", "--sub", k("unit2", CMD),
        "--queryable", k("unit1", "nav/last"),
        "--pub", f"{k('unit1', NAV)}={N_NAV}", "--pub", f"{k('unit1', ALERT)}={N_ALERT}",
        "--pub", f"{k('unit2', NAV)}={N_NAV}", "--pub", f"{k('unit2', ALERT)}={N_ALERT}",
        "--pub", f"{k('unit2', CMD)}={N_CMD}",
        "--get", k("unit2", "nav/last"), "--liveliness-get", "d2s2/*/alive/**"]),
    "unit2": dict(unit="unit2", plan=[
        "--sub", k("unit2", CMD), "--sub", k("unit1", NAV), "--sub", "d2s2/**",
        "--queryable", k("unit2", "nav/last"),
        "--pub", f"{k('unit2', NAV)}={N_NAV}", "--pub", f"{k('unit2', ALERT)}={N_ALERT}"]),
    "station": dict(unit="station", plan=[
        "--sub", "d2s2/*/nav/fused", "--sub", "d2s2/*/alert",
        "--pub", f"{k('unit1', CMD)}={N_CMD}", "--pub", f"{k('unit2', CMD)}={N_CMD}",
        "--get", "d2s2/*/nav/last", "--liveliness-get", "d2s2/*/alive/**"]),
    # Refused at the door: they ask for everything, as the station would.
    "no-credentials": dict(unit="station", plan=["--sub", "d2s2/**", "--pub", f"{k('unit1', CMD)}={N_CMD}"]),
    "foreign": dict(unit="station", plan=["--sub", "d2s2/**", "--pub", f"{k('unit1', CMD)}={N_CMD}"]),
}
ADMITTED = ["unit1", "unit2", "station"]


def _from(results, reader: str, sub: str, key: str, src: str) -> int:
    """How many messages on ``key`` from probe ``src`` reached ``reader``'s subscription ``sub``."""
    return sum(1 for m in results[reader]["received"][sub] if m["key"] == key and m["src"] == src)


def _others_data(results, reader: str, sub: str) -> int:
    """Messages from another probe on another unit's keys that reached ``reader``'s subscription (a
    session gets its own puts locally, and what the station sends to its own key space)."""
    return sum(1 for m in results[reader]["received"][sub]
               if m["src"] != reader and not m["key"].startswith(f"d2s2/{reader}/"))


# identity, action, expected, observed(results, probes). "station" is station-services (TLS) or
# the user "station"; "no-credentials" has no certificate / no user; "foreign" has a certificate
# from another CA with the station's common name / the station's user with a wrong password.
MATRIX = [
    ("unit1", "gets a session", True, lambda r, p: p.has_session("unit1")),
    ("unit1", "publishes its nav/fused -> station", N_NAV,
     lambda r, p: _from(r, "station", "d2s2/*/nav/fused", k("unit1", NAV), "unit1")),
    ("unit1", "publishes its alert -> station", N_ALERT,
     lambda r, p: _from(r, "station", "d2s2/*/alert", k("unit1", ALERT), "unit1")),
    ("unit1", "publishes unit2's nav/fused (spoof) -> station", 0,
     lambda r, p: _from(r, "station", "d2s2/*/nav/fused", k("unit2", NAV), "unit1")),
    ("unit1", "publishes unit2's alert (false man-down) -> station", 0,
     lambda r, p: _from(r, "station", "d2s2/*/alert", k("unit2", ALERT), "unit1")),
    ("unit1", "publishes unit2's alert/cmd (false clear) -> unit2", 0,
     lambda r, p: _from(r, "unit2", k("unit2", CMD), k("unit2", CMD), "unit1")),
    ("unit1", "receives its alert/cmd from the station", N_CMD,
     lambda r, p: _from(r, "unit1", k("unit1", CMD), k("unit1", CMD), "station")),
    ("unit1", "subscribes unit2's nav/fused", 0, lambda r, p: _others_data(r, "unit1", k("unit2", NAV))),
    ("unit1", "subscribes the team's nav (d2s2/*/nav/fused)", 0,
     lambda r, p: _others_data(r, "unit1", "d2s2/*/nav/fused")),
    ("unit1", "subscribes unit2's alert/cmd", 0, lambda r, p: _others_data(r, "unit1", k("unit2", CMD))),
    ("unit1", "queries unit2's nav/last (replies)", 0,
     lambda r, p: len(r["unit1"]["replies"][k("unit2", "nav/last")])),
    ("unit1", "lists the team's liveliness tokens (others')", 0,
     lambda r, p: sum(1 for t in r["unit1"]["tokens"]["d2s2/*/alive/**"] if not t.startswith("d2s2/unit1/"))),
    ("unit2", "gets a session", True, lambda r, p: p.has_session("unit2")),
    ("unit2", "publishes its nav/fused -> station", N_NAV,
     lambda r, p: _from(r, "station", "d2s2/*/nav/fused", k("unit2", NAV), "unit2")),
    ("unit2", "receives its alert/cmd from the station", N_CMD,
     lambda r, p: _from(r, "unit2", k("unit2", CMD), k("unit2", CMD), "station")),
    ("unit2", "subscribes unit1's nav/fused", 0, lambda r, p: _others_data(r, "unit2", k("unit1", NAV))),
    ("unit2", "subscribes everything (d2s2/**)", 0, lambda r, p: _others_data(r, "unit2", "d2s2/**")),
    ("station", "gets a session", True, lambda r, p: p.has_session("station")),
    ("station", "subscribes the team's nav (all units' own)", 2 * N_NAV,
     lambda r, p: _from(r, "station", "d2s2/*/nav/fused", k("unit1", NAV), "unit1")
     + _from(r, "station", "d2s2/*/nav/fused", k("unit2", NAV), "unit2")),
    ("station", "subscribes the team's alerts (all units' own)", 2 * N_ALERT,
     lambda r, p: _from(r, "station", "d2s2/*/alert", k("unit1", ALERT), "unit1")
     + _from(r, "station", "d2s2/*/alert", k("unit2", ALERT), "unit2")),
    ("station", "sends alert/cmd to unit1 and unit2 (delivered)", 2 * N_CMD,
     lambda r, p: _from(r, "unit1", k("unit1", CMD), k("unit1", CMD), "station")
     + _from(r, "unit2", k("unit2", CMD), k("unit2", CMD), "station")),
    ("station", "queries the team's nav/last (replies)", 2,
     lambda r, p: len(r["station"]["replies"]["d2s2/*/nav/last"])),
    ("station", "lists the team's liveliness tokens (units')", 2,
     lambda r, p: len({t for t in r["station"]["tokens"]["d2s2/*/alive/**"] if not t.startswith("d2s2/station/")})),
    ("no-credentials", "gets a session", False, lambda r, p: p.has_session("no-credentials")),
    ("foreign", "gets a session", False, lambda r, p: p.has_session("foreign")),
]


def _run(procs: Procs, workdir, endpoint: str, creds: dict) -> tuple[dict, Probes]:
    probes = Probes(procs, workdir)
    for name, spec in PLANS.items():
        probes.start(name, endpoint, creds[name], spec["unit"], spec["plan"])
    return probes.run(ADMITTED), probes


@pytest.fixture(scope="module")
def module_procs():
    group = Procs()
    try:
        yield group
    finally:
        group.close()


@pytest.fixture(scope="module")
def tls_matrix(module_procs, tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    work = tmp_path_factory.mktemp("acl-tls")
    pki = make_pki(work / "pki", "unit1", "unit2", "station-services")
    other_ca = make_pki(work / "other-ca", "station-services")
    port = free_port()
    router = localise(TLS / "router-station-tls.json5", work / "router.json5",
                      **{"config/tls/pki": str(pki), "tls/0.0.0.0:7448": f"tls/127.0.0.1:{port}"})
    module_procs.module("services.router", "--config", str(router)).wait_line("listening on", timeout=20)
    creds = {name: tls_client(work / f"{name}.json5", pki, name) for name in ("unit1", "unit2")}
    creds["station"] = tls_client(work / "station.json5", pki, "station-services")
    creds["no-credentials"] = tls_client(work / "no-credentials.json5", pki, None)
    creds["foreign"] = tls_client(work / "foreign.json5", other_ca, "station-services", ca=pki / "ca.pem")
    return _run(module_procs, work, f"tls/127.0.0.1:{port}", creds)


@pytest.fixture(scope="module")
def usrpwd_matrix(module_procs, tmp_path_factory):
    work = tmp_path_factory.mktemp("acl-usrpwd")
    port = free_port()
    router = localise(ACL / "router-station-acl.json5", work / "router.json5",
                      **{'"config/acl/users.txt"': json.dumps(str(ACL / "users.txt")),
                         "tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{port}"})
    module_procs.module("services.router", "--config", str(router)).wait_line("listening on", timeout=20)
    creds = {"unit1": ACL / "client-unit1.json5", "unit2": ACL / "client-unit2.json5",
             "station": ACL / "client-station.json5", "no-credentials": work / "none.json5",
             "foreign": work / "wrong.json5"}
    creds["no-credentials"].write_text("{}")
    creds["foreign"].write_text('{ transport: { auth: { usrpwd: { user: "station", password: "wrong" } } } }')
    return _run(module_procs, work, f"tcp/127.0.0.1:{port}", creds)


@pytest.mark.parametrize("mode", ["tls", "usrpwd"])
@pytest.mark.parametrize("identity, action, expected, observe", MATRIX,
                         ids=[f"{row[0]}: {row[1]}" for row in MATRIX])
def test_deny_matrix(request, mode, identity, action, expected, observe):
    results, probes = request.getfixturevalue(f"{mode}_matrix")
    assert observe(results, probes) == expected, f"{mode}: {identity} {action}"


def test_a_units_own_nav_arrives_complete_and_in_order(tls_matrix, usrpwd_matrix):
    for results, _ in (tls_matrix, usrpwd_matrix):
        for unit in ("unit1", "unit2"):
            seqs = [m["seq"] for m in results["station"]["received"]["d2s2/*/nav/fused"]
                    if m["key"] == k(unit, NAV) and m["src"] == unit]
            assert seqs == list(range(N_NAV))
