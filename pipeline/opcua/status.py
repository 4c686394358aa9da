"""OPC UA StatusCode -> the quality codes of the historian reader (``types.Q_*``).

A StatusCode is 32 bits (OPC 10000-4, 7.39): bits 31-30 the severity (00 Good, 01
Uncertain, 10 Bad, 11 reserved: treated as Bad), bits 29-16 the sub-code, the low bits
structure-changed, semantics-changed, info type, limit and overflow flags. The mapping uses
the severity and the sub-code only:

| StatusCode | quality |
|---|---|
| Good, and every Good sub-code but one (GoodClamped, ...) | good |
| GoodLocalOverride (0x00960000) | substituted |
| UncertainSubstituteValue (0x40910000) | substituted |
| every other Uncertain (LastUsableValue, SensorNotAccurate, InitialValue, ...) | questionable |
| Bad, every Bad sub-code (Timeout, SensorFailure, NoCommunication, OutOfService, ...) | bad |

A bad value is null in the record, as a historian's digital state is: the signal is bad
until its next good value (:mod:`pipeline.historian.resample`).
"""

from __future__ import annotations

from pipeline.historian.types import Q_BAD, Q_GOOD, Q_QUESTIONABLE, Q_SUBSTITUTED

SEVERITY_GOOD, SEVERITY_UNCERTAIN, SEVERITY_BAD = 0, 1, 2
_CODE_MASK = 0xFFFF0000  # severity + sub-code: the part that names the condition
GOOD_LOCAL_OVERRIDE = 0x00960000
UNCERTAIN_SUBSTITUTE_VALUE = 0x40910000
_SUBSTITUTED = frozenset({GOOD_LOCAL_OVERRIDE, UNCERTAIN_SUBSTITUTE_VALUE})

# A few codes by name, for the simulated DCS and for messages (the shell names any code
# through asyncua's table).
GOOD = 0x00000000
UNCERTAIN = 0x40000000
UNCERTAIN_LAST_USABLE_VALUE = 0x40900000
BAD = 0x80000000
BAD_TIMEOUT = 0x800A0000
BAD_NO_COMMUNICATION = 0x80310000
BAD_SENSOR_FAILURE = 0x808C0000
BAD_OUT_OF_SERVICE = 0x808D0000
BAD_CONFIGURATION_ERROR = 0x80890000
BAD_NO_DATA = 0x809B0000
BAD_TYPE_MISMATCH = 0x80740000


def severity(code: int) -> int:
    """0 Good, 1 Uncertain, 2 Bad (the reserved severity 3 counts as Bad)."""
    s = (int(code) >> 30) & 0x3
    return SEVERITY_BAD if s >= 2 else s


def quality_of_status(code: int) -> int:
    """The ``Q_*`` quality of an OPC UA StatusCode (table in the module docstring)."""
    c = int(code) & _CODE_MASK
    if c in _SUBSTITUTED:
        return Q_SUBSTITUTED
    s = severity(code)
    if s == SEVERITY_GOOD:
        return Q_GOOD
    if s == SEVERITY_UNCERTAIN:
        return Q_QUESTIONABLE
    return Q_BAD


def is_bad(code: int) -> bool:
    return severity(code) == SEVERITY_BAD
