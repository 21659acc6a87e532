"""CIM router -> station router over mutual TLS (config/tls/), with certificates made by make-certs.sh,
and the station's access control by certificate name across that router link: the station's
services connect with the shipped config/tls/client-station.json5."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from access import ACL, TLS, Probes, localise, make_pki, tls_client
from support import ROOT, free_port

N_OWN, N_SPOOF, N_CMD = 50, 20, 5


def _radio_rules(path):
    import zenoh

    conf = zenoh.Config.from_file(str(path))
    return {name: json.loads(conf.get_json(name)) for name in ("downsampling", "qos/network")}


@pytest.mark.parametrize("variant", [TLS / "router-station-tls.json5", ACL / "router-station-acl.json5"],
                         ids=["tls", "usrpwd"])
def test_secured_station_routers_treat_the_radio_as_the_plain_one(variant):
    plain = _radio_rules(ROOT / "config" / "router-station.json5")
    assert plain["downsampling"] and plain == _radio_rules(variant)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_make_certs_names_every_file_it_made(tmp_path):
    """Its last line is what to copy where: every certificate and key, by name, each one there."""
    out = tmp_path / "pki"
    proc = subprocess.run(["bash", str(TLS / "make-certs.sh"), str(out), "unit1", "unit2", "station-services"],
                          capture_output=True, text=True, timeout=60, check=True)
    head, _, names = proc.stdout.strip().splitlines()[-1].partition(": ")
    assert head == f"certificates in {out}"
    expected = ["ca.pem"] + [f"{n}.{ext}" for n in ("station", "unit1", "unit2", "station-services")
                             for ext in ("pem", "key")]
    assert names.split() == expected
    assert all((out / name).is_file() for name in expected)


@pytest.mark.timeout(120)
@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_cim_to_station_over_mutual_tls(procs, tmp_path):
    pki = make_pki(tmp_path / "pki", "unit1", "station-services")
    tls_port, cim_port = free_port(), free_port()
    station_conf = localise(TLS / "router-station-tls.json5", tmp_path / "station.json5",
                            **{"config/tls/pki": str(pki), "tls/0.0.0.0:7448": f"tls/127.0.0.1:{tls_port}"})
    cim_conf = localise(TLS / "router-cim-tls.json5", tmp_path / "cim.json5",
                        **{"config/tls/pki": str(pki), "tls/station:7448": f"tls/127.0.0.1:{tls_port}",
                           "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{cim_port}"})
    station_creds = tls_client(tmp_path / "client-station.json5", pki, "station-services")
    # a service of unit1's CIM needs no credentials of its own: the CIM router's certificate, unit1,
    # is its identity at the station
    _across_the_link(procs, tmp_path, station_conf, cim_conf, f"tls/127.0.0.1:{tls_port}",
                     f"tcp/127.0.0.1:{cim_port}", station_creds, None)


@pytest.mark.timeout(120)
def test_cim_to_station_with_user_and_password(procs, tmp_path):
    """config/acl/router-cim-acl.json5: the CIM router signs in to the station as unit1, and takes on
    loopback only what signs in to it as unit1 (its dictionary holds nothing else)."""
    station_port, cim_port = free_port(), free_port()
    station_conf = localise(ACL / "router-station-acl.json5", tmp_path / "station.json5",
                            **{'"config/acl/users.txt"': json.dumps(str(ACL / "users.txt")),
                               "tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{station_port}"})
    cim_conf = localise(ACL / "router-cim-acl.json5", tmp_path / "cim.json5",
                        **{'"config/acl/cim-users-unit1.txt"': json.dumps(str(ACL / "cim-users-unit1.txt")),
                           "tcp/station:7447": f"tcp/127.0.0.1:{station_port}",
                           "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{cim_port}"})
    probes, got = _across_the_link(procs, tmp_path, station_conf, cim_conf, f"tcp/127.0.0.1:{station_port}",
                                   f"tcp/127.0.0.1:{cim_port}", ACL / "client-station.json5",
                                   ACL / "client-unit1.json5", stray=True)
    # a process on the CIM without the unit's credentials got no session at all, and nothing across
    assert probes.has_session("stray") is False
    assert not [m for m in got["station"]["received"]["d2s2/*/nav/fused"] if m["src"] == "stray"]


def _across_the_link(procs, tmp_path, station_conf, cim_conf, station_ep, cim_ep, station_creds, cim_creds,
                     stray=False):
    """Unit1's nav crosses complete, a spoof of unit2's from unit1's CIM does not, the station's
    commands come back to unit1 and nothing of unit2's does."""
    procs.module("services.router", "--config", str(station_conf)).wait_line("listening on")
    procs.module("services.router", "--config", str(cim_conf)).wait_line("listening on")
    probes = Probes(procs, tmp_path)
    # On unit1's CIM, a service of its own router, publishing its nav and, as a misconfigured or
    # hostile service would, unit2's.
    probes.start("cim", cim_ep, cim_creds, "unit1", [
        "--sub", "d2s2/unit1/alert/cmd", "--sub", "d2s2/unit2/nav/fused",
        "--pub", f"d2s2/unit1/nav/fused={N_OWN}", "--pub", f"d2s2/unit2/nav/fused={N_SPOOF}"])
    probes.start("station", station_ep, station_creds, "station", [
        "--sub", "d2s2/*/nav/fused", "--pub", f"d2s2/unit1/alert/cmd={N_CMD}"])
    # The control for the spoof: unit2's nav from another station-side process reaches the same subscription.
    probes.start("legit", station_ep, station_creds, "station", ["--pub", f"d2s2/unit2/nav/fused={N_SPOOF}"])
    if stray:       # a process of the CIM without the unit's credentials
        probes.start("stray", cim_ep, None, "unit1", ["--pub", f"d2s2/unit1/nav/fused={N_SPOOF}"])
    got = probes.run(["cim", "station", "legit"])

    at_station = got["station"]["received"]["d2s2/*/nav/fused"]
    own = [m["seq"] for m in at_station if m["src"] == "cim" and m["key"] == "d2s2/unit1/nav/fused"]
    assert own == list(range(N_OWN))
    assert [m["src"] for m in at_station if m["key"] == "d2s2/unit2/nav/fused"] == ["legit"] * N_SPOOF
    # Back across the link: the station's commands to unit1, and nothing of unit2's.
    assert [m["src"] for m in got["cim"]["received"]["d2s2/unit1/alert/cmd"]] == ["station"] * N_CMD
    assert [m for m in got["cim"]["received"]["d2s2/unit2/nav/fused"] if m["src"] != "cim"] == []
    return probes, got
