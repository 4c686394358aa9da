"""The ``hrsg`` command line: one module per command in :mod:`hrsg.commands`."""
