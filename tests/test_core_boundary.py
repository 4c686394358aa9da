"""The pure core never imports the shell's transports, argument parsing or the wall clock."""

from __future__ import annotations

import ast
import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pipeline

PIPELINE_DIR = Path(pipeline.__file__).parent


def test_pipeline_imports_no_zenoh_or_mcap() -> None:
    # A fresh interpreter, so modules imported by other tests do not count.
    mods = [m.name for m in pkgutil.walk_packages(pipeline.__path__, "pipeline.")]
    assert mods, "pipeline has no modules"
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "bad = [m for m in ('zenoh', 'mcap') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"pipeline pulled in: {out.stdout.strip()}"


# Modules the core must not import: the transports, argument parsing, the shell itself, and
# the wall clock and logging (the core works in event time and returns its diagnostics).
FORBIDDEN_MODULES = {"zenoh", "mcap", "argparse", "services", "hrsg", "time", "logging"}
# datetime is allowed for conversions; reading the clock through it is not.
CLOCK_ATTRS = {"now", "utcnow", "today"}


def _chain(node: ast.AST) -> list[str]:
    """Names of an attribute chain: ``_dt.datetime.now`` -> ["_dt", "datetime", "now"]."""
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
    return parts[::-1]


def boundary_offences(source: str, where: str) -> list[str]:
    """Imports of forbidden modules (any alias, any ``from`` form) and clock reads."""
    offences: list[str] = []
    datetime_names = {"datetime", "date"}  # names bound to datetime classes or the module
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in FORBIDDEN_MODULES:
                    offences.append(f"{where}:{node.lineno}: import {a.name}")
                if a.name == "datetime":
                    datetime_names.add(a.asname or "datetime")
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] in FORBIDDEN_MODULES:
                offences.append(f"{where}:{node.lineno}: from {node.module} import ...")
            if node.module == "datetime":
                datetime_names.update(a.asname or a.name for a in node.names)
        elif isinstance(node, ast.Call):
            chain = _chain(node.func)
            if (len(chain) >= 2 and chain[-1] in CLOCK_ATTRS
                    and any(c in datetime_names for c in chain[:-1])):
                offences.append(f"{where}:{node.lineno}: {'.'.join(chain)}()")
    return offences


def test_pipeline_source_uses_no_shell_modules_or_wall_clock() -> None:
    # Static check of our own source: third-party libraries may import argparse or time
    # internally (scipy does), but no pipeline module may.
    offenders: list[str] = []
    for path in sorted(PIPELINE_DIR.rglob("*.py")):
        offenders += boundary_offences(path.read_text(), str(path.relative_to(PIPELINE_DIR.parent)))
    assert not offenders, "pure core breaks the boundary:\n" + "\n".join(offenders)


def test_boundary_check_catches_every_form() -> None:
    bad = {
        "import time": 1, "from time import monotonic": 1, "import time as t": 1,
        "import logging": 1, "from logging import getLogger": 1, "import zenoh.ext": 1,
        "from mcap.writer import Writer": 1, "import argparse as ap": 1,
        "import datetime as _dt\n_dt.datetime.now()": 1,
        "from datetime import datetime\ndatetime.utcnow()": 1,
        "from datetime import date as D\nD.today()": 1,
        "from services.transport.bus import Bus": 1,
    }
    for src, n in bad.items():
        assert len(boundary_offences(src, "x")) == n, src
    good = ["import datetime as _dt\n_dt.datetime.fromtimestamp(0, _dt.UTC)",
            "import numpy as np\nnp.now = 1", "from zoneinfo import ZoneInfo"]
    for src in good:
        assert boundary_offences(src, "x") == [], src


def test_every_pipeline_module_imports() -> None:
    for m in pkgutil.walk_packages(pipeline.__path__, "pipeline."):
        importlib.import_module(m.name)
