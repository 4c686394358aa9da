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


FORBIDDEN_IMPORTS = {"zenoh", "mcap", "argparse", "services", "hrsg", "logging.config"}
# Reading the wall clock: the core works in event time (t_ns from the data).
FORBIDDEN_CALLS = {("time", "time"), ("time", "time_ns"), ("datetime", "now"),
                   ("datetime", "utcnow"), ("date", "today")}


def test_pipeline_source_uses_no_shell_modules_or_wall_clock() -> None:
    # Static check of our own source: third-party libraries may import argparse internally
    # (scipy does, through numpy.f2py), but no pipeline module may.
    offenders: list[str] = []
    for path in sorted(PIPELINE_DIR.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for n in names:
                if n in FORBIDDEN_IMPORTS or n.split(".")[0] in FORBIDDEN_IMPORTS - {"logging"}:
                    offenders.append(f"{path.relative_to(PIPELINE_DIR.parent)}: import {n}")
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name)
                and (node.func.value.id, node.func.attr) in FORBIDDEN_CALLS
            ):
                offenders.append(
                    f"{path.relative_to(PIPELINE_DIR.parent)}:{node.lineno}: "
                    f"{node.func.value.id}.{node.func.attr}()"
                )
    assert not offenders, "pure core breaks the boundary:\n" + "\n".join(offenders)


def test_every_pipeline_module_imports() -> None:
    for m in pkgutil.walk_packages(pipeline.__path__, "pipeline."):
        importlib.import_module(m.name)
