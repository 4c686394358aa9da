"""The simulated DCS's tag table: a scenario run as the DCS's OPC UA server serves it.

``hrsg serve dcs-sim`` runs a scenario of :mod:`pipeline.scenarios` (the high-fidelity
plant in closed loop with the DCS's cascade PI, exactly as ``hrsg simulate`` does) and
serves every tick's measurements as OPC UA variables, one per plant tag
(:data:`pipeline.scenarios.tags.TAGS`: KKS names, the export units a DCS shows: t/h, %,
MPa), at the pace the speed sets. This module is the pure part: which value and which
StatusCode each tag has at each tick, faults included.

Faults: the scenario's own (``spec.faults``, as :func:`~pipeline.scenarios.export.
historian_view` applies them: ``bad`` with the digital-state text mapped to a Bad
StatusCode -- an I/O timeout is ``BadTimeout``; ``frozen``: the value stuck, status Good;
``spike``; ``gap``: the server stops updating every tag, as a DCS whose I/O server hangs),
the leak itself (a process fault, in the plant), and extra faults given on the command line
(:class:`ExtraFault`): ``offset`` (a meter reading off by a constant, Good),
``frozen``, ``bad`` (BadTimeout) and ``gap``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.opcua import status as sc
from pipeline.scenarios.export import historian_view
from pipeline.scenarios.spec import SimResult
from pipeline.scenarios.tags import DIGITAL_STATES, TAGS, TagSpec

# Digital state of the simulated historian -> the StatusCode a DCS's server gives.
STATE_CODES: dict[str, int] = {
    "I/O Timeout": sc.BAD_TIMEOUT,
    "Bad Input": sc.BAD_SENSOR_FAILURE,
    "No Data": sc.BAD_NO_COMMUNICATION,
    "Scan Off": sc.BAD_OUT_OF_SERVICE,
    "Calc Failed": sc.BAD_CONFIGURATION_ERROR,
    "Bad": sc.BAD,
}
EXTRA_KINDS = ("offset", "frozen", "bad", "gap")


@dataclass(frozen=True)
class ExtraFault:
    """A fault added on the command line: ``KIND:SIGNAL:START_S:DURATION_S[:MAGNITUDE]``
    (``gap`` takes ``all`` or any signal name; it stops every tag)."""

    kind: str  # offset | frozen | bad | gap
    signal: str  # canonical signal; ignored for gap
    start_s: float  # from the start of the run [s]
    duration_s: float  # [s]
    magnitude: float = 0.0  # offset: added to the reading [canonical units]


def parse_fault(text: str) -> ExtraFault:
    """``offset:m_spray:600:1200:0.8`` -> ExtraFault; ValueError with the reason."""
    parts = text.split(":")
    if len(parts) not in (4, 5) or parts[0] not in EXTRA_KINDS:
        raise ValueError(f"fault {text!r}: expected KIND:SIGNAL:START_S:DURATION_S[:MAGNITUDE] "
                         f"with KIND one of {', '.join(EXTRA_KINDS)}")
    kind, sig = parts[0], parts[1]
    signals = {t.signal for t in TAGS}
    if kind != "gap" and sig not in signals:
        raise ValueError(f"fault {text!r}: unknown signal {sig!r} (known: "
                         f"{', '.join(sorted(signals))})")
    try:
        start, dur = float(parts[2]), float(parts[3])
        mag = float(parts[4]) if len(parts) == 5 else 0.0
    except ValueError:
        raise ValueError(f"fault {text!r}: START_S, DURATION_S and MAGNITUDE are numbers") \
            from None
    if start < 0 or dur <= 0:
        raise ValueError(f"fault {text!r}: START_S >= 0 and DURATION_S > 0 required")
    if kind == "offset" and mag == 0.0:
        raise ValueError(f"fault {text!r}: an offset needs a MAGNITUDE")
    return ExtraFault(kind, sig, start, dur, mag)


@dataclass
class DcsTable:
    """Per tag and tick: the served value (export units) and StatusCode; per tick whether
    the server updates at all (False inside a gap)."""

    tags: tuple[TagSpec, ...]
    t_ns: NDArray[np.int64]  # (n,) source timestamps, UTC ns
    values: NDArray[np.float64]  # (n, k) export units; NaN where bad
    status: NDArray[np.uint32]  # (n, k) StatusCodes
    updates: NDArray[np.bool_]  # (n,) False: the server does not update (a gap)
    labels: list[str]  # (n,) fault labels, "" where none

    @property
    def n(self) -> int:
        return len(self.t_ns)


def build_table(result: SimResult, extra: tuple[ExtraFault, ...] = ()) -> DcsTable:
    """The table of a simulated run, its faults and ``extra`` applied (module docstring)."""
    view = historian_view(result)
    n, dt = result.n, result.spec.period_s
    tags = TAGS
    values = np.empty((n, len(tags)))
    status = np.zeros((n, len(tags)), dtype=np.uint32)
    updates = view.present.copy()
    labels = list(view.labels)
    for j, tag in enumerate(tags):
        v = view.values[tag.signal].copy()
        code = view.state[tag.signal]
        st = np.zeros(n, dtype=np.uint32)
        bad = code > 0
        if bad.any():
            lut = np.array([sc.GOOD] + [STATE_CODES.get(s, sc.BAD) for s in DIGITAL_STATES],
                           dtype=np.uint32)
            st[bad] = lut[code[bad]]
        values[:, j] = v
        status[:, j] = st
    col = {t.signal: j for j, t in enumerate(tags)}
    for f in extra:
        i0 = min(max(round(f.start_s / dt), 0), n)
        i1 = min(max(i0 + round(f.duration_s / dt), i0 + 1), n)
        if i0 >= n:
            continue
        if f.kind == "gap":
            updates[i0:i1] = False
        else:
            j = col[f.signal]
            if f.kind == "offset":
                values[i0:i1, j] += f.magnitude
            elif f.kind == "frozen":
                values[i0:i1, j] = values[i0, j]
            else:  # bad: an I/O timeout
                values[i0:i1, j] = np.nan
                status[i0:i1, j] = sc.BAD_TIMEOUT
        for k in range(i0, i1):
            lab = f"{f.kind}:{f.signal}"
            labels[k] = f"{labels[k]};{lab}" if labels[k] else lab
    factors = np.array([t.factor for t in tags])
    served = values * factors  # canonical -> export units (t/h, %, MPa)
    served[status != sc.GOOD] = np.nan
    return DcsTable(tags, result.t_ns.copy(), served, status, updates, labels)
