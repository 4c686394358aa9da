"""The shell's layout: the flat module names of earlier releases still import."""

from __future__ import annotations

import importlib

import services


def test_every_moved_module_imports_under_its_old_name_as_the_same_module() -> None:
    for old, new in services.MOVED.items():
        assert importlib.import_module(old) is importlib.import_module(new), old


def test_from_services_import_an_old_name() -> None:
    from services import keys, registry  # type: ignore[attr-defined]
    from services.runtime import registry as new_registry
    from services.transport import keys as new_keys

    assert keys is new_keys and registry is new_registry


def test_the_shell_loads_no_native_zenoh_binding_unless_it_opens_a_session() -> None:
    """Every module of services/ but the Zenoh adapter imports without zenoh (a fresh
    interpreter): the stream services, the runners, the supervisor and the configuration
    run on the in-memory bus in tests without the native binding; the stream services and
    the runners without mcap too."""
    import pkgutil
    import subprocess
    import sys

    mods = [m.name for m in pkgutil.walk_packages(services.__path__, "services.")
            if m.name != "services.transport.zenoh_bus"]
    assert "services.runtime.stream" in mods and "services.ops.supervisor" in mods
    stream = ["services.runtime.stream", "services.runtime.threads", "services.stages.estimator",
              "services.stages.leakage", "services.stages.controller", "services.stages.gains",
              "services.stages.plant", "services.ops.supervisor"]
    code = (
        "import importlib, sys\n"
        f"for m in {stream!r}: importlib.import_module(m)\n"
        "first = [m for m in ('zenoh', 'mcap') if m in sys.modules]\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "print(','.join(first) + ';' + ','.join(m for m in ('zenoh',) if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == ";", f"imported (stream modules; all modules): {out}"


def test_the_names_of_the_former_runtime_module_import_from_its_package() -> None:
    import services.runtime as rt

    for name, sub in rt.FORMER.items():
        assert getattr(rt, name) is getattr(importlib.import_module(f"services.runtime.{sub}"),
                                            name), name
    from services.model_setup import Window  # type: ignore[attr-defined]

    from services.storage.sources import Window as StorageWindow

    assert Window is StorageWindow
