"""Status text and digital states -> quality codes (``types.Q_*``).

Digital states: historians (PI/AVEVA above all) write text in the value column when a point
has no valid number: ``I/O Timeout``, ``Bad Input``, ``Shutdown``, ``Scan Off``, ``No Data``,
``Calc Failed``, ``Bad``, ... Such a row has value null and quality bad, and the signal stays
bad until its next good value. :data:`DIGITAL_STATES` lists the PI system states; any other
text in a value column is treated the same way and counted as ``unknown_digital_state``.

Status (or quality) column text, compared case-insensitively:

- good: empty, Good, OK, Valid, Normal, Annotated, G, 0 (PI: no error), 192-215 and
  220-255 (OPC good);
- substituted: Substituted, Subst, Manual, Manual Input, Replaced, Edited, Override,
  Local Override, S, 216-219 (OPC local override);
- questionable: Questionable, Uncertain, Doubtful, Suspect, Estimated, Last Known Value,
  Q, U, 64-191 (OPC uncertain);
- bad: Bad, Bad Quality, Error, Invalid, Fault, Failed, Not Connected, Comm Failure,
  Device Failure, Sensor Failure, Out of Service, Config Error, B, every digital state,
  1-63 (OPC bad).

A composite status (``Good, Annotated``; ``Questionable|Substituted``) takes the worst of its
known parts. Text matching none of these is questionable, counted as ``unknown_status``.
"""

from __future__ import annotations

import re

from pipeline.historian.types import Q_BAD, Q_GOOD, Q_QUESTIONABLE, Q_SUBSTITUTED

# PI "SYSTEM" digital state set (the ones an export shows for an analog point).
DIGITAL_STATES: tuple[str, ...] = (
    "I/O Timeout", "Bad Input", "Bad Output", "Bad Quality", "Bad", "Shutdown", "Scan Off",
    "Scan On", "Scan Timeout", "No Data", "No Sample", "No Result", "Calc Failed", "Calc Off",
    "Calc Timeout", "Calc Overflow", "Bad Total", "Invalid Data", "Invalid Float", "Over Range",
    "Under Range", "Out of Serv", "Unit Down", "Pt Created", "Arc Off-line", "Not Connect",
    "Comm Fail", "Configure", "Intf Shut", "Error", "Doubtful", "Equip Fail", "Failed",
    "Set to Bad", "Bad Data", "Not Connected", "Out of Service", "Sensor Fail", "Invalid",
)
_DIGITAL = {s.lower() for s in DIGITAL_STATES}

_GOOD = {"", "good", "ok", "valid", "normal", "g", "0", "annotated", "good quality"}
_SUBST = {"substituted", "subst", "substitute", "manual", "manual input", "replaced", "edited",
          "override", "local override", "s", "substituted value"}
_QUEST = {"questionable", "uncertain", "doubtful", "suspect", "estimated", "last known value",
          "q", "u", "uncertain quality"}
_BAD = {"bad", "bad quality", "error", "invalid", "fault", "failed", "not connected",
        "comm failure", "device failure", "sensor failure", "out of service", "config error",
        "b"} | _DIGITAL
# Severity order for "worst of": bad > questionable > substituted > good.
_RANK = {Q_GOOD: 0, Q_SUBSTITUTED: 1, Q_QUESTIONABLE: 2, Q_BAD: 3}
_SPLIT = re.compile(r"\s*[,|;/+]\s*")


def is_digital_state(text: str) -> bool:
    """True when ``text`` is a known PI system digital state (case-insensitive)."""
    return text.strip().lower() in _DIGITAL


def _single(t: str) -> int | None:
    if t in _GOOD:
        return Q_GOOD
    if t in _SUBST:
        return Q_SUBSTITUTED
    if t in _QUEST:
        return Q_QUESTIONABLE
    if t in _BAD:
        return Q_BAD
    if re.fullmatch(r"\d{1,3}|0x[0-9a-f]{1,2}", t):
        code = int(t, 16) if t.startswith("0x") else int(t)
        if code == 0:
            return Q_GOOD
        if code > 255:
            return None
        if 216 <= code <= 219:
            return Q_SUBSTITUTED
        if code >= 192:
            return Q_GOOD
        return Q_QUESTIONABLE if code >= 64 else Q_BAD
    return None


def status_quality(text: str) -> tuple[int, bool]:
    """``(Q_* code, known)`` of a status text; unknown text is questionable, known False."""
    t = text.strip().strip("\"'").strip().lower()
    q = _single(t)
    if q is not None:
        return q, True
    parts = [p for p in _SPLIT.split(t) if p]
    codes = [c for c in (_single(p) for p in parts) if c is not None]
    if codes and len(parts) > 1:
        return max(codes, key=lambda c: _RANK[c]), True
    return Q_QUESTIONABLE, False


def worse(q1: int, q2: int) -> int:
    """The worse of two record qualities (bad > questionable > substituted > good)."""
    return q1 if _RANK.get(q1, 3) >= _RANK.get(q2, 3) else q2
