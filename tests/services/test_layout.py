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
