"""One error root for the project.

Every error the tool raises on purpose derives from :class:`HrsgError`. Errors about bad input
also subclass :class:`ValueError`, and carry where the problem is (file, line, tag) so the
command line can print one line and exit with status 2.
"""

from __future__ import annotations


class HrsgError(Exception):
    """Root of all errors raised on purpose by this project."""


class InputError(HrsgError, ValueError):
    """Bad input at the edge: a file, a row, a tag, a config value.

    The message is built here, in one format: ``FILE:LINE: tag TAG: reason``, each part
    present only when known.
    """

    def __init__(
        self,
        reason: str,
        *,
        file: str | None = None,
        line: int | None = None,
        tag: str | None = None,
    ) -> None:
        self.reason = reason
        self.file = file
        self.line = line
        self.tag = tag
        where = ""
        if file is not None:
            where = file if line is None else f"{file}:{line}"
            where += ": "
        elif line is not None:
            where = f"line {line}: "
        if tag is not None:
            where += f"tag {tag}: "
        super().__init__(f"{where}{reason}")


class ConfigError(InputError):
    """A configuration file (TOML, tag map, site config) is invalid."""


class UsageError(HrsgError, ValueError):
    """The command line was used wrongly (a flag combination that cannot work)."""
