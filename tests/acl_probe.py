"""One identity's attempts on the bus, for the access-control tests (tests/test_access_control.py).

    python tests/acl_probe.py --zenoh-config ID.json5 --connect EP --unit unit1 \
        --sub d2s2/unit2/nav/fused --queryable d2s2/unit1/nav/last \
        --pub d2s2/unit1/nav/fused=20 --get d2s2/unit2/nav/last --liveliness-get 'd2s2/*/alive/**' \
        --go GO_FILE --stop STOP_FILE --out RESULT.json

Opens a session through services.common (so with the identity of its
``--zenoh-config``: a certificate or a user/password), declares its
subscribers and queryables and prints ``ready``; when GO_FILE exists it
publishes (``KEY=N``: N messages of the key's type, with the key's own unit
in ``unit``, as a spoofer would), queries, prints ``sent``; when STOP_FILE
exists it writes what each subscriber received, what each query got and
which liveliness tokens it saw, and prints ``done``. A probe whose session is
refused never prints ``ready`` (the session keeps being retried, as a
service's is).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus_peer import nav_fields  # noqa: E402
from bus_schema import Alert, AlertCommand, NavState, encode, keys  # noqa: E402
from services.common import Publisher, Service, add_bus_arguments, bus_config_from_args, cli  # noqa: E402

MATCH_WAIT_S = 10.0  # how long the publishers wait for the router to report a matching remote subscriber
QUERY_TIMEOUT_S = 5.0


def _fields(cls, i: int) -> dict:
    if cls is NavState:
        return nav_fields(i)
    if cls is Alert:
        return dict(t_ns=time.time_ns(), kind="alarm", reason=f"probe {i}", lat_deg=52.0, lon_deg=4.0, h_m=10.0)
    if cls is AlertCommand:
        return dict(t_ns=time.time_ns(), command="clear", reason=f"probe {i}")
    raise ValueError(f"the probe publishes nav, alert and alert/cmd keys, not {cls.__name__}")


def _wait_file(path: str, svc: Service) -> bool:
    while not os.path.exists(path):
        if svc.sleep(0.02):
            return False
    return True


def _pub_spec(text: str) -> tuple[str, int]:
    key, _, count = text.rpartition("=")
    if not key or not count.isdigit():
        raise argparse.ArgumentTypeError(f"expected KEY=COUNT, got {text!r}")
    return key, int(count)


@cli
def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--name", default="probe")
    parser.add_argument("--sub", action="append", default=[], metavar="KEYEXPR")
    parser.add_argument("--queryable", action="append", default=[], metavar="KEY")
    parser.add_argument("--pub", action="append", default=[], type=_pub_spec, metavar="KEY=COUNT")
    parser.add_argument("--get", action="append", default=[], metavar="KEYEXPR")
    parser.add_argument("--liveliness-get", action="append", default=[], metavar="KEYEXPR")
    parser.add_argument("--go", required=True)
    parser.add_argument("--stop", required=True)
    parser.add_argument("--out", required=True)
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    bus = bus_config_from_args(args)
    with Service(args.name, bus) as svc:
        subs = {expr: svc.subscriber(expr) for expr in args.sub}
        # nav/last as fusion answers it: one NavState, under the queryable's own key.
        nav_last = encode(NavState(v=1, unit=svc.unit, src=svc.src, seq=0, **nav_fields(0)))
        queryables = [svc.session.declare_queryable(key, lambda query, key=key: query.reply(key, nav_last))
                      for key in args.queryable]
        print("ready", flush=True)
        if not _wait_file(args.go, svc):
            return 0
        # A spoofer puts the key's unit in the message, not its own. Publishers stay declared until the end,
        # so nothing sent is cut short.
        pubs = [(Publisher(svc.session, key, keys.message_type(key), unit=keys.parse(key).unit, src=svc.src), key,
                 count) for key, count in args.pub]
        # Wait (once, for all keys) until the router reports another session's subscriber on each key: a
        # subscriber of this probe's own session matches at once, before the other probes' subscriptions
        # have reached the router. A key nobody else may see waits to the deadline, then is sent anyway.
        remote = [svc.session.declare_publisher(key, allowed_destination=zenoh.Locality.REMOTE) for key, _ in args.pub]
        deadline = time.monotonic() + MATCH_WAIT_S
        while time.monotonic() < deadline and not all(probe.matching_status.matching for probe in remote):
            if svc.sleep(0.02):
                return 0
        for probe in remote:
            probe.undeclare()
        sent = {}
        for pub, key, count in pubs:
            for i in range(count):
                pub.put(**_fields(pub.cls, i))
            sent[key] = count
        # Every query at once (each denied one waits its whole timeout).
        pending = [("replies", expr, svc.session.get(expr, timeout=QUERY_TIMEOUT_S)) for expr in args.get]
        pending += [("tokens", expr, svc.session.liveliness().get(expr, timeout=QUERY_TIMEOUT_S))
                    for expr in args.liveliness_get]
        answers: dict = {"replies": {}, "tokens": {}}
        for kind, expr, handler in pending:
            answers[kind][expr] = sorted(str(reply.ok.key_expr) for reply in handler if reply.ok is not None)
        print(json.dumps({"sent": sent}), flush=True)
        if not _wait_file(args.stop, svc):
            return 0
        received = {expr: [{"key": item.key, "src": item.msg.src.rsplit("-", 1)[0], "seq": item.msg.seq}
                           for item in sub.drain()] for expr, sub in subs.items()}
        Path(args.out).write_text(json.dumps({"received": received, "sent": sent, **answers}))
        for queryable in queryables:
            queryable.undeclare()
        print("done", flush=True)
    return 0


if __name__ == "__main__":
    main()
