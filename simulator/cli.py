"""``device-sim``: the three devices on pseudo-terminals in real time, or a batch MCAP.

::

    device-sim --scenario NAME [--seed N] --ports-file FILE.json [--duration S] [--publish-truth] [bus options]
    device-sim --scenario NAME [--seed N] --batch OUTDIR [--duration S] [--raw]
    device-sim --scenario NAME [--seed N] --serve HOST:PORT [--ports-file FILE.json] [--duration S]

Real-time mode writes ``{"imu": "/dev/pts/N", "compass": ..., "gps": ...}`` to
FILE.json once the ptys are open, prints one line per port, streams until the
scenario (or ``--duration``) ends and exits 0; SIGINT / SIGTERM end it early,
also with 0. ``--publish-truth`` also publishes the truth at 10 Hz on
``{prefix}/{unit}/truth`` (for recordings of the simulated system; fusion
never reads it). Batch mode writes OUTDIR/<scenario>-s<seed>.mcap. ``--serve``
serves the devices on TCP ports PORT (imu), PORT+1 (compass), PORT+2 (gps), as
a ser2net serial server does: the readers open ``socket://HOST:PORT``, so no
pty has to be shared (compose.yaml's ``sim`` profile).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from services.common import ArgumentParser, ConfigError, add_bus_arguments, bus_config_from_args, cli, stop_on_signals

from . import scenario as scenario_mod


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="device-sim", description="Simulated IMU 6DOF v4, OS5000 compass and NMEA GPS.")
    parser.add_argument("--scenario", required=True,
                        help=f"shipped scenario ({', '.join(scenario_mod.names())}) or a path to a .json file")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--ports-file", metavar="FILE.json",
                      help="real time on ptys; write their paths here (with --serve: the socket:// URLs)")
    mode.add_argument("--batch", metavar="OUTDIR", help="write OUTDIR/<scenario>-s<seed>.mcap and exit")
    mode.add_argument("--serve", metavar="HOST:PORT",
                      help="real time on TCP ports PORT, PORT+1, PORT+2 (imu, compass, gps), as ser2net serves a "
                           "serial device; PORT 0: free ports")
    parser.add_argument("--urls-file", metavar="FILE.json", help="with --serve: write the socket:// URLs here")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of scenario time")
    parser.add_argument("--raw", action="store_true", help="batch: also write raw/{device} RawChunks")
    parser.add_argument("--publish-truth", action="store_true",
                        help="real time: publish the truth on {prefix}/{unit}/truth through the bus")
    add_bus_arguments(parser)
    return parser


def _check(args) -> scenario_mod.Scenario:
    if args.seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {args.seed}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
    if args.raw and not args.batch:
        raise ConfigError("--raw needs --batch")
    if args.publish_truth and args.batch:
        raise ConfigError("--publish-truth is for real time (batch files always hold the truth)")
    if args.urls_file and not args.serve:
        raise ConfigError("--urls-file needs --serve")
    if args.serve:
        host, _, port = args.serve.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65533:
            raise ConfigError(f"--serve {args.serve!r}: must be HOST:PORT (PORT 0-65533)")
        args.serve = (host, int(port))
    for name in ("ports_file", "urls_file"):
        if getattr(args, name):
            parent = Path(getattr(args, name)).resolve().parent
            if not parent.is_dir():
                raise ConfigError(f"--{name.replace('_', '-')} {getattr(args, name)}: no such directory {parent}")
    try:
        return scenario_mod.load(args.scenario)
    except scenario_mod.ScenarioError as exc:
        raise ConfigError(str(exc)) from None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sc = _check(args)
    bus = bus_config_from_args(args)
    if args.batch:
        from .batch import write_batch
        t0 = time.monotonic()
        try:
            path = write_batch(args.scenario, args.seed, args.batch, duration_s=args.duration, raw=args.raw,
                               prefix=bus.prefix, unit=bus.unit)
        except OSError as exc:
            raise ConfigError(f"--batch {args.batch}: {exc.strerror or exc}") from None
        print(f"device-sim: wrote {path} in {time.monotonic() - t0:.1f} s", flush=True)
        return 0
    return _realtime(args, sc, bus)


def _realtime(args, sc, bus) -> int:
    from . import realtime

    stop = threading.Event()
    stop_on_signals(stop)

    def log(line: str) -> None:
        print(line, flush=True)

    where = Path(args.urls_file or args.ports_file) if (args.urls_file or args.ports_file) else None
    try:
        if args.publish_truth:
            from bus_schema import keys
            from bus_schema.messages import Truth
            from services.common import Service
            with Service("device-sim", bus, install_signals=False) as svc:
                pub = svc.publisher(keys.truth(svc.prefix, svc.unit), Truth)
                counters = realtime.run(sc, args.seed, where, duration_s=args.duration, stop=stop,
                                        truth_publisher=pub, log=log, serve=args.serve)
        else:
            counters = realtime.run(sc, args.seed, where, duration_s=args.duration, stop=stop, log=log,
                                    serve=args.serve)
    except OSError as exc:          # a TCP port taken, an address not on this host
        raise ConfigError(f"--serve {args.serve[0]}:{args.serve[1]}: {exc.strerror or exc}") from None
    summary = ", ".join(f"{d} {c['written']} B written {c['dropped']} dropped" for d, c in counters.items())
    log(f"device-sim: done ({'stopped' if stop.is_set() else 'scenario over'}): {summary}")
    return 0


main = cli(main)

if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
