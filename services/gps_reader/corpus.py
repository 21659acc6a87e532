"""The gpsd regression corpus through the NMEA decoder, checked against gpsd's own output.

    python -m services.gps_reader.corpus [DIR]     # default ../shared/data/gpsd

For each ``X.log`` (NMEA as a receiver sent it; ``#`` header lines are
gpsfake's, not the receiver's, and are skipped as gpsfake does) and its
``X.log.chk`` (gpsd's JSON, each report preceded by the sentence that
triggered it): every TPV with a fix (``mode >= 2``, lat/lon present) is
compared with the fix this decoder built from the epoch that the triggering
sentence belongs to (or, when the trigger is a sentence the decoder skips,
such as GSV, from the latest sentence it used before it). Agreement is
|dlat| and |dlon| <= 1e-6 degrees. A TPV that gpsd built from a sentence
whose own flags say the position is invalid (GGA quality 0, RMC/GLL status
V), for which this decoder publishes no position, is counted apart
(``rx-inv``), not as agreement. Times are not compared: gpsd's ``.chk``
times for old receivers can be 1024 weeks off.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from devices.nmea import Fix, NmeaDecoder

TOLERANCE_DEG = 1e-6
DEFAULT_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "gpsd"


@dataclass
class CorpusResult:
    name: str
    lines: int = 0  # receiver lines (header comments excluded)
    sentences_ok: int = 0  # valid sentences of the used types
    ignored: int = 0
    bad: dict = field(default_factory=dict)
    fixes: int = 0  # fixes assembled
    fixes_with_position: int = 0
    tpv_fix: int = 0  # gpsd TPVs with mode >= 2 and lat/lon
    agree: int = 0
    receiver_invalid: int = 0  # gpsd reported a fix from a sentence whose own flags say "no valid position"
    max_err_deg: float = 0.0
    disagreements: list = field(default_factory=list)

    @property
    def agreement(self) -> float:
        return self.agree / self.tpv_fix if self.tpv_fix else 1.0


def receiver_lines(log: Path) -> list[bytes]:
    """The receiver's lines of a capture, with their line ends, without gpsfake's ``#`` comments."""
    return [line for line in log.read_bytes().splitlines(keepends=True) if not line.startswith(b"#")]


def decode_lines(lines: list[bytes]) -> tuple[NmeaDecoder, list[Fix], dict[int, int]]:
    """Feed lines one by one; returns the decoder, the fixes and line number -> index of the last sentence used."""
    dec = NmeaDecoder()
    fixes: list[Fix] = []
    last_index_at_line: dict[int, int] = {}
    for number, line in enumerate(lines):
        fixes.extend(dec.feed(line, 0))
        last_index_at_line[number] = dec.parser.ok - 1  # sentence indices count the used sentences
    fixes.extend(dec.flush())
    return dec, fixes, last_index_at_line


def check(log: Path) -> CorpusResult:
    result = CorpusResult(log.name)
    lines = receiver_lines(log)
    result.lines = len(lines)
    dec, fixes, last_index_at_line = decode_lines(lines)
    result.sentences_ok = dec.parser.ok
    result.ignored = sum(dec.parser.ignored.values())
    result.bad = dict(dec.parser.bad)
    result.fixes = len(fixes)
    result.fixes_with_position = sum(1 for f in fixes if f.fields["lat_deg"] is not None)
    fix_of_index = {i: f for f in fixes for i in f.indices}
    stripped = [line.strip() for line in lines]
    chk = Path(str(log) + ".chk")
    pointer, current = 0, -1
    for raw in chk.read_text(errors="replace").splitlines():
        raw = raw.strip()
        if not raw.startswith("{"):
            text = raw.encode()
            for j in range(pointer, len(stripped)):
                if stripped[j] == text:
                    current, pointer = j, j + 1
                    break
            continue
        try:
            report = json.loads(raw)
        except json.JSONDecodeError:
            continue
        if report.get("class") != "TPV" or report.get("mode", 0) < 2 or "lat" not in report or "lon" not in report:
            continue
        result.tpv_fix += 1
        index = last_index_at_line.get(current, -1)
        fix = fix_of_index.get(index)
        if fix is None or fix.fields["lat_deg"] is None:
            if fix is not None and _receiver_said_invalid(fix):
                result.receiver_invalid += 1
                what = "receiver flags the position invalid (GGA quality 0 / RMC,GLL status V); gpsd used it"
            else:
                what = "no fix"
            result.disagreements.append((current, what, report["lat"], report["lon"]))
            continue
        err = max(abs(fix.fields["lat_deg"] - report["lat"]), abs(fix.fields["lon_deg"] - report["lon"]))
        result.max_err_deg = max(result.max_err_deg, err)
        if err <= TOLERANCE_DEG:
            result.agree += 1
        else:
            result.disagreements.append((current, f"{err:.2e} deg", report["lat"], report["lon"]))
    return result


def _receiver_said_invalid(fix: Fix) -> bool:
    """The fix has no position because every position sentence of its epoch said the position is invalid."""
    return fix.fields["fix"] == 0 and any(name[2:] in ("GGA", "RMC", "GLL") for name in fix.fields["sentences"])


def run(directory: Path) -> list[CorpusResult]:
    return [check(log) for log in sorted(directory.glob("*.log"))]


def table(results: list[CorpusResult]) -> str:
    head = (f"{'file':34} {'lines':>6} {'ok':>5} {'ign':>5} {'bad (reason:n)':24} {'fixes':>6} {'w/pos':>6} "
            f"{'gpsd TPV':>8} {'agree':>6} {'rx-inv':>6} {'max err deg':>11}")
    rows = [head, "-" * len(head)]
    for r in results:
        bad = ",".join(f"{k}:{v}" for k, v in sorted(r.bad.items())) or "-"
        rows.append(f"{r.name:34} {r.lines:6d} {r.sentences_ok:5d} {r.ignored:5d} {bad:24} {r.fixes:6d} "
                    f"{r.fixes_with_position:6d} {r.tpv_fix:8d} {r.agree:6d} {r.receiver_invalid:6d} {r.max_err_deg:11.1e}")
    total_tpv = sum(r.tpv_fix for r in results)
    total_agree = sum(r.agree for r in results)
    invalid = sum(r.receiver_invalid for r in results)
    rows.append(f"total: {len(results)} files, {sum(r.sentences_ok for r in results)} sentences used, "
                f"{sum(r.fixes for r in results)} fixes; {total_agree}/{total_tpv} gpsd TPVs with a fix agree "
                f"to {TOLERANCE_DEG:g} deg, {invalid} more are positions the receiver itself flagged invalid")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    directory = Path(argv[0]) if argv else DEFAULT_DIR
    if not directory.is_dir():
        print(f"corpus: error: {directory}: no such directory", file=sys.stderr)
        return 2
    results = run(directory)
    print(table(results))
    for r in results:
        for line, what, lat, lon in r.disagreements[:3]:
            print(f"  {r.name} line {line + 1}: {what} (gpsd {lat}, {lon})")
    return 0 if all(r.agree + r.receiver_invalid == r.tpv_fix for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
