"""Every installed command answers --help (DESIGN §3), as a new user would run it from the venv."""

from __future__ import annotations

import re
import subprocess
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from support import PYTHON, ROOT

SCRIPTS = sorted(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])
SUBCOMMANDS = [("fusion", "offline"), ("fusion", "smooth"), ("recorder", "recover"), ("recorder", "replay")]


def _help(argv: tuple[str, ...]) -> tuple[tuple[str, ...], subprocess.CompletedProcess]:
    exe = Path(PYTHON).parent / argv[0]
    return argv, subprocess.run([str(exe), *argv[1:], "--help"], capture_output=True, text=True, timeout=60,
                                cwd=ROOT, stdin=subprocess.DEVNULL)


def test_every_command_and_subcommand_answers_help():
    assert len(SCRIPTS) >= 10
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(_help, [(s,) for s in SCRIPTS] + SUBCOMMANDS))
    for argv, proc in results:
        assert proc.returncode == 0, (argv, proc.stderr)
        assert proc.stdout.startswith("usage: "), (argv, proc.stdout[:200])
        assert argv[-1] in proc.stdout.splitlines()[0], (argv, proc.stdout.splitlines()[0])
        assert len(proc.stdout.splitlines()) > 3 and not proc.stderr.strip(), (argv, proc.stderr)


def test_every_option_of_every_command_is_in_the_docs():
    """A user who reads README.md and docs/ meets every option --help lists (by its short form,
    ``-o``, where it has one), so the docs cannot fall behind a new option unnoticed."""
    docs = "\n".join(p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])

    def named(option: str) -> bool:
        return re.search(rf"(?<![\w-]){re.escape(option)}(?![\w-])", docs) is not None

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(_help, [(s,) for s in SCRIPTS] + SUBCOMMANDS))
    missing = []
    for argv, proc in results:
        short = dict((long, short) for short, long in re.findall(r"^\s+(-\w)(?: \S+)?, (--[\w-]+)", proc.stdout, re.M))
        options = set(re.findall(r"(?<![\w-])(--[a-z][\w-]*)", proc.stdout)) - {"--help"}
        missing += [f"{' '.join(argv)} {o}" for o in sorted(options) if not named(o) and not named(short.get(o, o))]
    assert not missing, missing


def _run(argv: tuple[str, ...]) -> tuple[tuple[str, ...], subprocess.CompletedProcess]:
    exe = Path(PYTHON).parent / argv[0]
    return argv, subprocess.run([str(exe), *argv[1:]], capture_output=True, text=True, timeout=60, cwd=ROOT,
                                stdin=subprocess.DEVNULL)


def test_a_subcommand_names_itself_in_its_one_line_errors(tmp_path):
    """`fusion smooth --no-such-option` says `fusion smooth: error: ...`, as its usage line does: a user who
    ran `fusion smooth` is not told about `fusion`'s options. The same for an error found after the
    arguments were parsed (an input that is not there)."""
    missing = str(tmp_path / "missing.mcap")
    cases = [(*sub, "--no-such-option") for sub in SUBCOMMANDS]
    cases += [("fusion", "smooth", missing, "-o", str(tmp_path / "out.mcap")),
              ("fusion", "offline", missing, "-o", str(tmp_path / "out.mcap"))]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(_run, cases))
    for argv, proc in results:
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, (argv, proc.stderr)
        assert lines[0].startswith(f"{argv[0]} {argv[1]}: error: "), (argv, lines[0])
    assert "no such file" in results[-1][1].stderr
    # the command itself keeps its own name
    argv, proc = _run(("fusion", "--rate", "x"))
    assert proc.returncode == 2 and proc.stderr.startswith("fusion: error: argument --rate"), proc.stderr
