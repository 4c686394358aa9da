"""The pure core never imports the shell's transports or argument parsing."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import pipeline


def test_pipeline_imports_no_zenoh_mcap_argparse() -> None:
    # A fresh interpreter, so modules imported by other tests do not count.
    mods = [m.name for m in pkgutil.walk_packages(pipeline.__path__, "pipeline.")]
    assert mods, "pipeline has no modules"
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "bad = [m for m in ('zenoh', 'mcap', 'argparse') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"pipeline pulled in: {out.stdout.strip()}"


def test_every_pipeline_module_imports() -> None:
    for m in pkgutil.walk_packages(pipeline.__path__, "pipeline."):
        importlib.import_module(m.name)
