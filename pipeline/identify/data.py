"""The fitting window: which ticks may be fitted, and an account of those that may not.

Input is the historian reader's tick arrays (``signals``, ``t_ns (n,)``, ``values (n, k)``,
``quality (n, k)`` with ``pipeline.historian.types.Q_*`` codes), so the fit does not depend
on the reader. Ticks are placed on a regular grid of the window's period; every grid tick is
either used or excluded for exactly one reason, in this order of precedence:

* ``gap``: no tick in the input at that time, or a null/``stale`` value (the reader marks
  values beyond ``max_gap_s`` so);
* ``bad_quality``: quality ``bad``, or a non-finite value of any other quality;
* ``questionable``: quality ``questionable`` (the reader's own stuck/spike flags);
* ``stuck``: a measured analog value that does not change for ``stuck_after_s`` or longer
  (detected here, whatever the reader said);
* ``short_segment``: usable, but in a run of usable ticks shorter than ``min_segment_s``.

Only the signals the fit uses are looked at. An optional signal that is usable on less than
half the window is dropped from the fit (with a warning) rather than excluding the ticks.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.historian.types import Q_BAD, Q_QUESTIONABLE, Q_STALE

# Signals the fit may use, and which it must have.
REQUIRED = ("T_sh_out", "m_steam")
OPTIONAL = ("T_dsh_out", "T_dsh_in", "T_spray", "T_gt", "m_spray", "u_cmd")
# Analog measurements that always fluctuate on a running plant: a long flat run is a fault.
STUCK_CHECKED = ("T_sh_out", "T_dsh_out", "T_dsh_in", "m_steam", "T_gt")
REASONS = ("gap", "bad_quality", "questionable", "stuck", "short_segment")

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WindowOptions:
    """How the fitting window is cleaned and split."""

    stuck_after_s: float = 600.0  # a measured value unchanged this long is a stuck sensor [s]
    stuck_tol: float = 1e-9  # a change at or below this counts as unchanged [canonical units]
    spray_moving_kg_s: float = 0.1  # u_cmd range that makes a flat m_spray a stuck meter [kg/s]
    min_segment_s: float = 120.0  # usable runs shorter than this are not fitted [s]
    train_fraction: float = 0.8  # first fraction of usable ticks (by time) fitted; rest held out
    min_signal_fraction: float = 0.5  # optional signals usable on less of the window are dropped


@dataclass
class Exclusions:
    """Account of the window: ``total_ticks == used_ticks + sum(ticks.values())``."""

    total_ticks: int = 0  # grid ticks from the first to the last input tick
    used_ticks: int = 0  # ticks fitted or held out for evaluation
    ticks: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REASONS, 0))
    by_signal: dict[str, dict[str, int]] = field(default_factory=dict)  # signal -> reason -> n
    stuck_runs: list[tuple[str, int, int]] = field(default_factory=list)  # signal, t0_ns, t1_ns

    @property
    def balanced(self) -> bool:
        return self.total_ticks == self.used_ticks + sum(self.ticks.values())

    def as_dict(self) -> dict[str, object]:
        return {
            "total_ticks": self.total_ticks,
            "used_ticks": self.used_ticks,
            "excluded_ticks": dict(self.ticks),
            "by_signal": {s: dict(r) for s, r in self.by_signal.items()},
            "stuck_runs": [
                {"signal": s, "start_ns": a, "end_ns": b} for s, a, b in self.stuck_runs
            ],
        }


@dataclass
class FitData:
    """A cleaned window on a regular grid. Columns hold NaN where a tick is not usable.

    ``segments`` are ``(start, stop)`` index ranges of consecutive usable ticks (stop
    exclusive), split at ``split_index`` into ``train`` (fitted) and ``test`` (held out).
    """

    period_s: float  # grid period [s]
    t_ns: NDArray[np.int64]  # (n,) grid times, UTC ns
    columns: dict[str, FloatArray]  # signal -> (n,) canonical units, NaN where not usable
    usable: NDArray[np.bool_]  # (n,) tick is fitted or held out
    train: list[tuple[int, int]]  # segments of the first train_fraction of usable ticks
    test: list[tuple[int, int]]  # segments of the rest
    split_index: int  # first grid index of the held-out part
    exclusions: Exclusions
    warnings: list[str]
    water_signal: str  # "m_spray" (measured total water) or "u_cmd" (demand, valve assumed)
    demand: FloatArray | None = None  # (n,) u_cmd [kg/s] beside a measured flow; NaN = unusable

    def has(self, signal: str) -> bool:
        return signal in self.columns

    @property
    def n_train(self) -> int:
        return sum(b - a for a, b in self.train)

    @property
    def n_test(self) -> int:
        return sum(b - a for a, b in self.test)


def _grid(t_ns: NDArray[np.int64]) -> tuple[float, NDArray[np.int64], NDArray[np.int64]]:
    """Period (median tick spacing), the regular grid and each input tick's grid index."""
    if len(t_ns) < 2:
        raise InputError("fewer than two ticks in the fitting window")
    dt = np.diff(t_ns)
    if np.any(dt <= 0):
        raise InputError("tick times must increase strictly")
    period_ns = int(np.median(dt))
    idx = np.rint((t_ns - t_ns[0]) / period_ns).astype(np.int64)
    n = int(idx[-1]) + 1
    grid = t_ns[0] + np.arange(n, dtype=np.int64) * period_ns
    return period_ns / 1e9, grid, idx


def _runs(flag: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(start, stop) of the runs of True in ``flag``."""
    x = np.concatenate(([False], flag, [False])).astype(np.int8)
    d = np.diff(x)
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1)
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def flat_runs(
    v: FloatArray, ok: NDArray[np.bool_], tol: float, min_len: int
) -> list[tuple[int, int]]:
    """Runs of at least ``min_len`` consecutive ok ticks whose value changes by <= tol."""
    same = np.zeros(len(v), dtype=bool)
    with np.errstate(invalid="ignore"):
        step_same = (np.abs(np.diff(v)) <= tol) & ok[1:] & ok[:-1]
    # A tick belongs to a flat run when it equals its predecessor or its successor.
    same[1:] |= step_same
    same[:-1] |= step_same
    out: list[tuple[int, int]] = []
    for a, b in _runs(same):
        # split the run where consecutive ticks differ (two flat plateaus side by side)
        brk = np.flatnonzero(~step_same[a : b - 1]) + a + 1
        edges = [a, *brk.tolist(), b]
        out.extend((s, e) for s, e in itertools.pairwise(edges) if e - s >= min_len)
    return out


def prepare(
    signals: tuple[str, ...],
    t_ns: NDArray[np.int64],
    values: FloatArray,
    quality: NDArray[np.int8],
    options: WindowOptions | None = None,
) -> FitData:
    """Clean a window of ticks for fitting (module docstring). Raises InputError when a
    required signal is absent or nothing usable is left."""
    opt = options or WindowOptions()
    t_ns = np.asarray(t_ns, dtype=np.int64)
    values = np.asarray(values, dtype=float)
    quality = np.asarray(quality, dtype=np.int8)
    if values.shape != (len(t_ns), len(signals)) or quality.shape != values.shape:
        raise InputError(
            f"tick arrays disagree: t_ns {t_ns.shape}, values {values.shape}, "
            f"quality {quality.shape}, {len(signals)} signals"
        )
    for s in REQUIRED:
        if s not in signals:
            raise InputError(f"signal {s} is required for the fit and is not mapped", tag=s)
    period_s, grid, idx = _grid(t_ns)
    n = len(grid)
    warnings: list[str] = []

    # Per signal: value on the grid and the tick-level reason code (0 = ok).
    code_of = {r: i + 1 for i, r in enumerate(REASONS)}
    cols: dict[str, FloatArray] = {}
    codes: dict[str, NDArray[np.int8]] = {}
    for j, s in enumerate(signals):
        if s not in REQUIRED + OPTIONAL:
            continue
        v = np.full(n, np.nan)
        q = np.full(n, Q_STALE, dtype=np.int8)
        v[idx] = values[:, j]
        q[idx] = quality[:, j]
        c = np.zeros(n, dtype=np.int8)
        finite = np.isfinite(v)
        c[(q == Q_QUESTIONABLE)] = code_of["questionable"]
        c[(q == Q_BAD) | (~finite & (q != Q_STALE))] = code_of["bad_quality"]
        c[(q == Q_STALE) & ~finite] = code_of["gap"]
        c[(q == Q_STALE) & finite] = code_of["gap"]
        cols[s] = v
        codes[s] = c

    def why_unusable(s: str) -> str:
        """What makes signal ``s`` unusable, by share of the window's ticks."""
        c = codes[s]
        parts = [f"{name.replace('_', ' ')} on {100 * float(np.mean(c == k)):.0f} %"
                 for name, k in code_of.items() if k and np.any(c == k)]
        return ", ".join(parts) or "no value"

    # Optional signals too sparse to use are dropped rather than excluding the ticks.
    why_unusable_dropped: dict[str, str] = {}
    for s in list(cols):
        frac = float(np.mean(codes[s] == 0))
        if s in REQUIRED:
            if frac == 0.0:
                raise InputError(f"signal {s} is in the data but has no usable tick in the "
                                 f"window ({why_unusable(s)} of the ticks)", tag=s)
            continue
        if frac < opt.min_signal_fraction:
            warnings.append(
                f"{s}: usable on {100 * frac:.0f} % of the window only; not used by the fit"
            )
            why_unusable_dropped[s] = f"usable on {100 * frac:.0f} % of the ticks only (" \
                f"{why_unusable(s)})"
            del cols[s], codes[s]

    water = "m_spray" if "m_spray" in cols else "u_cmd"
    if water not in cols:
        present = [s for s in ("m_spray", "u_cmd") if s in signals]
        detail = "; ".join(f"{s} in the data but {why_unusable_dropped.get(s, 'unusable')}"
                           for s in present) or "neither is mapped or in the data"
        raise InputError(f"no usable spray signal (m_spray or u_cmd): {detail}",
                         tag=present[0] if present else "m_spray")
    if water == "u_cmd":
        warnings.append(
            "m_spray not measured: the spray demand u_cmd is taken as the water flow (linear valve)"
        )
    # The demand, when the flow is measured, does not decide which ticks are fitted: it is
    # kept apart (with its own usability) for the valve characteristic.
    u_grid: FloatArray | None = None
    if "u_cmd" in cols and water == "m_spray":
        u_grid = np.where(codes["u_cmd"] == 0, cols["u_cmd"], np.nan)
        del cols["u_cmd"], codes["u_cmd"]

    # Stuck sensors, on values not already excluded.
    min_len = max(2, round(opt.stuck_after_s / period_s))
    stuck_runs: list[tuple[str, int, int]] = []
    for s in cols:
        if s not in STUCK_CHECKED and s != "m_spray":
            continue
        ok = codes[s] == 0
        for a, b in flat_runs(cols[s], ok, opt.stuck_tol, min_len):
            if s == "m_spray":
                # A flat flow is only suspicious when the valve demand moves meanwhile.
                if u_grid is None:
                    if abs(float(cols[s][a])) <= opt.stuck_tol:
                        continue
                else:
                    seg = u_grid[a:b]
                    seg = seg[np.isfinite(seg)]
                    if len(seg) == 0 or float(np.ptp(seg)) <= opt.spray_moving_kg_s:
                        continue
            codes[s][a:b] = np.where(codes[s][a:b] == 0, code_of["stuck"], codes[s][a:b])
            stuck_runs.append((s, int(grid[a]), int(grid[b - 1])))

    # Tick-level reason: the first reason by precedence over the signals used.
    tick_code = np.zeros(n, dtype=np.int8)
    for r in REASONS[:-1]:
        k = code_of[r]
        hit = np.zeros(n, dtype=bool)
        for c in codes.values():
            hit |= c == k
        tick_code[(tick_code == 0) & hit] = k
    usable = tick_code == 0
    min_seg = max(2, round(opt.min_segment_s / period_s))
    segments = []
    for a, b in _runs(usable):
        if b - a < min_seg:
            tick_code[a:b] = code_of["short_segment"]
            usable[a:b] = False
        else:
            segments.append((a, b))
    if not segments:
        raise InputError(
            "no usable stretch of data in the fitting window "
            f"(need {opt.min_segment_s:g} s of consecutive good ticks)"
        )

    # 80/20 by time: the split tick is where the cumulative usable count reaches the fraction.
    cum = np.cumsum(usable)
    target = opt.train_fraction * cum[-1]
    split = int(np.searchsorted(cum, target, side="left")) + 1
    train: list[tuple[int, int]] = []
    test: list[tuple[int, int]] = []
    for a, b in segments:
        if b <= split:
            train.append((a, b))
        elif a >= split:
            test.append((a, b))
        else:
            for lo, hi, part in ((a, split, train), (split, b, test)):
                if hi - lo >= min_seg:
                    part.append((lo, hi))
                else:  # a sliver cut off by the split: too short to simulate
                    tick_code[lo:hi] = code_of["short_segment"]
                    usable[lo:hi] = False
    ex = Exclusions(total_ticks=n, used_ticks=int(usable.sum()))
    for r in REASONS:
        ex.ticks[r] = int(np.sum(tick_code == code_of[r]))
    for s, c in codes.items():
        counts = {r: int(np.sum(c == code_of[r])) for r in REASONS[:-1]}
        ex.by_signal[s] = {r: k for r, k in counts.items() if k}
    ex.stuck_runs = stuck_runs

    if not train:
        raise InputError("no usable stretch of data left to fit before the held-out part")
    if not test:
        warnings.append("no usable stretch of data held out: held-out errors not available")

    clean = {s: np.where(usable, v, np.nan) for s, v in cols.items()}
    return FitData(
        period_s=period_s,
        t_ns=grid,
        columns=clean,
        usable=usable,
        train=train,
        test=test,
        split_index=split,
        exclusions=ex,
        warnings=warnings,
        water_signal=water,
        demand=u_grid,
    )
