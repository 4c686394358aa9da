"""One exit-status policy for every process of the project: commands, service children, the
supervisor's reading of its children.

========  ==========================================================================
status    meaning
========  ==========================================================================
0         done
1         failed (a service crashed, did not come up, a plant model raised): a
          supervisor restarts such a child
2         bad input or usage (:class:`~pipeline.errors.InputError`, ``ConfigError``,
          ``UsageError``): one line on stderr; the same input fails the same way, so a
          supervisor never restarts such a child (DESIGN section 4)
130       interrupted (SIGINT/SIGTERM), the run closed cleanly
========  ==========================================================================
"""

from __future__ import annotations

from pipeline.errors import InputError, UsageError

OK = 0
FAILED = 1
BAD_INPUT = 2
INTERRUPTED = 130

# Exception classes that mean bad input or usage (also as names: a child reports the class
# name of its error in its result file)
BAD_INPUT_ERRORS: tuple[type[BaseException], ...] = (InputError, UsageError)
BAD_INPUT_NAMES = frozenset({"InputError", "ConfigError", "UsageError"})


def is_bad_input(exc: BaseException | None) -> bool:
    """``exc`` says the input or the usage is wrong (exit 2, never restarted)."""
    return isinstance(exc, BAD_INPUT_ERRORS)


def exit_status(exc: BaseException | None) -> int:
    """The status of a process that ended with ``exc`` (None: done)."""
    if exc is None:
        return OK
    return BAD_INPUT if is_bad_input(exc) else FAILED


def restartable(returncode: int) -> bool:
    """A supervised child that exited with ``returncode`` may be restarted: it failed (or
    was killed by a signal), and not on bad input."""
    return returncode not in (OK, BAD_INPUT)
