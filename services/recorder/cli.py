"""Command line of ``recorder``: record (default), ``recover`` and ``replay``.

::

    recorder [-o PATH] [--keys KEYEXPR]... [--rotate-mb N] [--rotate-s S] [--foxglove] [bus options]
    recorder recover BROKEN.mcap -o FIXED.mcap
    recorder replay FILE.mcap [--speed 1|N|max] [--topics KEY]... [--unit NEW] [--raw-to-pty] [bus options]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from bus_schema import keys
from bus_schema.mcap import open_recording
from services.common import ArgumentParser, ConfigError, add_bus_arguments, bus_config_from_args, cli

from .sink import DEFAULT_FLUSH_S, SinkConfig


def _record_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="recorder", description="Record the bus to MCAP (docs/recording.md).",
        epilog="Subcommands: `recorder recover BROKEN.mcap -o FIXED.mcap`, "
               "`recorder replay FILE.mcap ...` (see `recorder replay --help`).")
    parser.add_argument("-o", "--output", metavar="PATH",
                        help="output file (default d2s2-{unit}-{UTC time}.mcap); with rotation the segments are "
                             "PATH's stem + -000, -001, ...")
    parser.add_argument("--keys", action="append", metavar="KEYEXPR",
                        help="key expression to record, repeatable (default {prefix}/**)")
    parser.add_argument("--rotate-mb", type=float, metavar="N", help="start a new file after N MB")
    parser.add_argument("--rotate-s", type=float, metavar="S", help="start a new file after S seconds")
    parser.add_argument("--foxglove", action="store_true",
                        help="also write a foxglove.LocationFix JSON channel for each nav/fused key")
    parser.add_argument("--flush-s", type=float, default=DEFAULT_FLUSH_S, metavar="S",
                        help=f"close the chunk and write it out at least this often (default {DEFAULT_FLUSH_S}; "
                             "a crash loses at most this much)")
    parser.add_argument("--no-fsync", action="store_true",
                        help="do not fsync at each flush (survives kill -9 but not power loss)")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    parser.add_argument("--recover-gap-s", type=float, default=2.0, metavar="S",
                        help="when a unit's nav/fused resumes after a silence longer than S (a radio cut), ask "
                             "its fusion for what was missed (nav/history) and record that too; 0: never "
                             "(default 2)")
    parser.add_argument("--recover-period-s", type=float, default=1.0, metavar="S",
                        help="... one NavState per S seconds of what was missed (the radio's nav rate; default 1)")
    add_bus_arguments(parser)
    return parser


def _recover_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="recorder recover",
                                     description="Salvage every complete record of an unfinished MCAP file.")
    parser.add_argument("input", metavar="BROKEN.mcap")
    parser.add_argument("-o", "--output", required=True, metavar="FIXED.mcap")
    return parser


def _replay_parser() -> argparse.ArgumentParser:
    # --unit NEW replaces the bus option of the same name: the replay lives under the unit it publishes.
    parser = ArgumentParser(prog="recorder replay", conflict_handler="resolve",
                                     description="Republish a recording in t_ns order with its original pacing.")
    add_bus_arguments(parser)
    parser.add_argument("input", metavar="FILE.mcap")
    parser.add_argument("--speed", default="1", metavar="1|N|max",
                        help="pacing: 1 = real time, N = N times faster, max = as fast as possible")
    parser.add_argument("--topics", action="append", default=[], metavar="KEY",
                        help="key or key expression to replay, repeatable (default: everything but health and alert/cmd, "
                             "whose recorded clears would reach a live pass-monitor)")
    parser.add_argument("--unit", metavar="NEW",
                        help="republish as unit NEW: keys and each message's unit field (decode, replace, re-encode)")
    parser.add_argument("--raw-to-pty", action="store_true",
                        help="write raw/{device} chunks to pseudo-terminals for the readers (paths printed)")
    parser.add_argument("--ports-file", metavar="FILE.json",
                        help='with --raw-to-pty: write {"imu": "/dev/pts/N", ...} here once the terminals are open')
    parser.add_argument("--wait-readers", type=float, default=30.0, metavar="S",
                        help="with --raw-to-pty: wait up to S seconds for a reader to open every terminal before "
                             "the first byte (default 30)")
    parser.add_argument("--hold-s", type=float, default=2.0, metavar="S",
                        help="with --raw-to-pty: keep the terminals open S seconds after the readers have read "
                             "everything, so they finish their last frames (default 2; SIGTERM ends it early)")
    parser.add_argument("--start-delay", type=float, default=0.0, metavar="S",
                        help="wait S more seconds before the first message (default 0)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (it is off when not a TTY)")
    return parser


def _positive(option: str, value: float | None) -> None:
    """A float option must be a finite number above zero (nan/inf would never flush or rotate)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{option} must be a finite number above zero, got {value}")


def _not_negative(option: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"{option} must be a finite number, zero or more, got {value}")


def _mb(value: float | None) -> int | None:
    _positive("--rotate-mb", value)
    if value is None:
        return None
    nbytes = int(value * 1_000_000)
    if nbytes <= 0:
        raise ConfigError(f"--rotate-mb must be at least one byte, got {value}")
    return nbytes


def record_main(argv: list[str]) -> int:
    from .service import RecorderConfig, default_output, run

    args = _record_parser().parse_args(argv)
    bus = bus_config_from_args(args)
    _mb(args.rotate_mb)
    _positive("--rotate-s", args.rotate_s)
    if not (math.isfinite(args.flush_s) and 0 < args.flush_s <= 1.0):
        raise ConfigError(f"--flush-s must be in (0, 1] (a crash may lose at most a second), got {args.flush_s}")
    keyexprs = tuple(args.keys or [keys.everything(bus.prefix)])
    for expr in keyexprs:
        _check_keyexpr(expr)
    path = Path(args.output) if args.output else default_output(bus.unit)
    if path.is_dir():
        path = path / default_output(bus.unit)
    if not path.parent.exists():
        raise ConfigError(f"-o {path}: directory {path.parent} does not exist")
    options = {"keys": list(keyexprs), "rotate_mb": args.rotate_mb, "rotate_s": args.rotate_s,
               "foxglove": args.foxglove, "flush_s": args.flush_s, "fsync": not args.no_fsync,
               "compression": args.compression, "connect": list(bus.connect), "prefix": bus.prefix,
               "unit": bus.unit, "zenoh_config": bus.zenoh_config or ""}
    sink = SinkConfig(path=path, rotate_bytes=_mb(args.rotate_mb), rotate_s=args.rotate_s, flush_s=args.flush_s,
                      fsync=not args.no_fsync, foxglove=args.foxglove, compression=args.compression,
                      session={"config": json.dumps(options, sort_keys=True), "unit": bus.unit,
                               "prefix": bus.prefix, "command": " ".join(["recorder", *argv])})
    if not (math.isfinite(args.recover_gap_s) and args.recover_gap_s >= 0):
        raise ConfigError(f"--recover-gap-s must be >= 0, got {args.recover_gap_s}")
    _positive("--recover-period-s", args.recover_period_s)
    return run(RecorderConfig(bus=bus, sink=sink, keyexprs=keyexprs, options=options,
                              recover_gap_s=args.recover_gap_s, recover_period_s=args.recover_period_s))


def _check_keyexpr(expr: str) -> None:
    import zenoh

    try:
        zenoh.KeyExpr(expr)
    except Exception as exc:  # zenoh.ZError
        reason = str(exc).split(" at /")[0]
        raise ConfigError(f"--keys {expr!r}: not a key expression ({reason})") from None


def recover_main(argv: list[str]) -> int:
    from .recover import NotMcapError, recover

    args = _recover_parser().parse_args(argv)
    src, dst = Path(args.input), Path(args.output)
    if not src.is_file():
        raise ConfigError(f"{src}: no such file")
    if not dst.parent.exists():
        raise ConfigError(f"-o {dst}: directory {dst.parent} does not exist")
    _check_not_same(src, dst)
    try:
        report = recover(src, dst)
    except NotMcapError as exc:
        raise ConfigError(str(exc)) from None
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    except OSError as exc:
        if exc.filename is not None and Path(exc.filename) == src:
            raise ConfigError(f"cannot read {src}: {exc.strerror or exc}") from None
        raise ConfigError(f"cannot write {dst}: {exc.strerror or exc}") from None
    for line in report.lines():
        print(line)
    print(f"wrote {dst} in {report.seconds:.3f} s")
    return 0


def replay_main(argv: list[str]) -> int:
    from .replay import ReplayConfig, run

    args = _replay_parser().parse_args(argv)
    args.new_unit = args.unit
    bus = bus_config_from_args(args)
    path = Path(args.input)
    open_recording(path)     # missing, empty, damaged, unfinished: one line, before any session
    speed_text = str(args.speed).strip().lower()
    if speed_text == "max":
        speed = None
    else:
        try:
            speed = float(speed_text)
        except ValueError:
            raise ConfigError(f"--speed must be a number or 'max', got {args.speed!r}") from None
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"--speed must be a finite number above zero or 'max', got {args.speed!r}")
    if args.new_unit is not None:
        try:
            keys.unit_all(bus.prefix, args.new_unit)
        except ValueError as exc:
            raise ConfigError(f"--unit: {exc}") from None
    for expr in args.topics:
        _check_keyexpr(expr)
    if args.ports_file and not args.raw_to_pty:
        raise ConfigError("--ports-file needs --raw-to-pty")
    if args.raw_to_pty and args.new_unit:
        raise ConfigError("--unit and --raw-to-pty do not go together (the readers publish under their own unit)")
    _not_negative("--start-delay", args.start_delay)
    _not_negative("--wait-readers", args.wait_readers)
    _not_negative("--hold-s", args.hold_s)
    config = ReplayConfig(path=path, bus=bus, speed=speed, topics=tuple(args.topics), unit=args.new_unit,
                          raw_to_pty=args.raw_to_pty, ports_file=Path(args.ports_file) if args.ports_file else None,
                          start_delay_s=args.start_delay,
                          wait_readers_s=args.wait_readers,
                          hold_s=args.hold_s, progress=not args.no_progress)
    try:
        return run(config)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _check_not_same(src: Path, dst: Path) -> None:
    """``recover X -o X`` would replace the only copy with what was salvaged so far."""
    try:
        same = dst.exists() and src.samefile(dst)
    except OSError:
        same = False
    if same:
        raise ConfigError(f"-o {dst} is the input file; write the salvaged copy elsewhere")


main = cli(record_main, subcommands={"recover": recover_main, "replay": replay_main})
