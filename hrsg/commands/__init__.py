"""One module per ``hrsg`` command.

A command module defines ``NAME`` (the command word), ``HELP`` (one line), and
``add_arguments(parser)`` and ``run(args) -> int``. :mod:`hrsg.cli` discovers every module
here, so adding a command is adding a file.
"""
