"""The command line's error contract (DESIGN section 4): exit 2, one line, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import hrsg.cli


def run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hrsg.cli", *argv], capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize(
    "argv",
    [
        (),  # no command
        ("nosuch",),  # unknown command
        ("replay",),  # missing FILE
        ("replay", "x.csv", "--speed"),  # option without its value
        ("replay", "x.csv", "--speed", "fast"),  # value of the wrong type
        ("mcap",),  # missing subcommand
        ("inspect", "a.csv", "--no-such-flag"),
    ],
)
def test_usage_errors_are_one_line_and_exit_2(argv: tuple[str, ...]) -> None:
    out = run(*argv)
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stderr
    assert "error:" in lines[0] and "Traceback" not in out.stderr


def test_missing_input_file_is_one_line_exit_2() -> None:
    out = run("verify", "/nonexistent/run.mcap")
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "/nonexistent/run.mcap" in lines[0], out.stderr


def test_every_command_has_help() -> None:
    names = hrsg.cli._command_names()
    design = {"simulate", "inspect", "fit", "replay", "analyze", "compare", "train", "serve",
              "up", "mcap", "verify"}
    assert design <= set(names)
    for name in names:
        out = run(name, "--help")
        assert out.returncode == 0 and f"hrsg {name}" in out.stdout, name


def test_the_program_exits_quickly_without_losing_output_or_cleanup(tmp_path: Path) -> None:
    """hrsg.cli.exit_now (the console script's exit): the status, every byte written to
    stdout, and the atexit work (a temporary directory's finalizer) all survive."""
    script = ("import sys, tempfile\n"
              "from hrsg.cli import exit_now\n"
              "d = tempfile.TemporaryDirectory(dir=sys.argv[1])\n"
              "print(d.name)\n"
              "sys.stdout.write('x' * 200000 + '\\n')\n"
              "exit_now(3)\n")
    p = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True,
                       text=True, check=False)
    assert p.returncode == 3, p.stderr
    name, xs = p.stdout.splitlines()
    assert xs == "x" * 200000
    assert Path(name).parent == tmp_path and not Path(name).exists()
