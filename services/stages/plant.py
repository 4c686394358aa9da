"""Plant service: the closed-loop digital twin of ``hrsg replay --mode twin``.

In twin mode the replay publishes the historian's ticks on ``hrsg/<unit>/disturbance``
instead of ``sample``. This service runs a plant model in lock-step with the controller::

    tick 0:  measured = plant.reset(first historian values + true leak)
    tick k:  wait for command(t_{k-1})          (the controller's answer to sample k-1)
             measured = plant.step(u_{k-1}, historian values of tick k + true leak,
                                   dt = t_k - t_{k-1})
    publish sample(t_k, seq_k): the historian's values with the plant's measured signals
             replacing them (quality good), source = "plant"

so sample k is the plant's state after the spray commanded at k-1 was applied over
``[t_{k-1}, t_k)``. Nothing depends on timing: the same file, config and plant give the
same streams at any speed and in any process layout.

A plant that does not report ``u_cmd`` gets the command it was given as the sample's
``u_cmd`` (the historian's is the old DCS's, meaningless in the twin; the PINN and the
controller's bumpless start read it).

Disturbances handed to the plant: every historian value of the tick that is a finite
number of usable quality (good, substituted; others are left out, and a plant holds its
last value for a missing key: DESIGN section 4), plus ``leak_kg_s``, the true leak, from
``FILE.truth.csv`` beside the replayed file when there is one (linear between its rows,
held beyond them; ``[services.plant] truth = false`` turns it off), and
``meter_offset_kg_s``, the true offset of the spray flow meter, where that file has the
column (a ``meter-offset`` scenario, a random plant's offset case).

Which plant (``--plant``, ``RunConfig.plant``):

- none: our high-fidelity plant, :class:`pipeline.plant.hifi.HifiPlant`;
- ``module:Class``: a user's class, built with no arguments, DESIGN section 4's protocol
  (``reset(first) -> measured``, ``step(u_kg_s, disturbances, dt_s) -> measured``);
- a high-fidelity plant file (a path that exists, ``format = "hrsg-plant"``:
  :mod:`pipeline.plant.paramfile`, e.g. the ``FILE.plant.toml`` that ``benchmarks/unseen.py``
  writes beside a random plant's export): :class:`HifiPlant` with those parameters;
- a model file written by ``hrsg fit`` (any other path that exists):
  ``FittedPlant.from_file``.

A bad message (undecodable, out of order, a command for a tick not simulated or already
used) is counted in ``dropped``, reported as ``message.rejected`` and skipped.
"""

from __future__ import annotations

import bisect
import csv
import importlib
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import msgspec
import numpy as np

from pipeline.errors import ConfigError, HrsgError, InputError
from pipeline.messages import ControlCommand, PlantSample, encode
from pipeline.signals import is_usable
from services.runtime.config import RunConfig
from services.runtime.loader import Options, options
from services.runtime.stream import StreamService
from services.transport import keys
from services.transport.bus import Bus, Publisher, Subscription
from services.transport.clock import Clock

_command_dec = msgspec.json.Decoder(ControlCommand)


class PlantModel(Protocol):
    """DESIGN section 4: built with no arguments."""

    def reset(self, first: dict[str, float]) -> dict[str, float]: ...
    def step(self, u_kg_s: float, disturbances: dict[str, float], dt_s: float
             ) -> dict[str, float]: ...


class PlantError(HrsgError):
    """The plant model failed (its exception, or a result that is not a dict of numbers)."""


class PlantOptions(Options, frozen=True):
    """``[services.plant]`` of a site TOML (or ``RunConfig.services_cfg``)."""

    truth: bool = True  # take the true leak from FILE.truth.csv beside the replayed file
    truth_file: str | None = None  # an explicit truth file instead [CSV: t_ns, leak_kg_s]
    max_pending_ticks: int = 256  # disturbance ticks read ahead at most [ticks]

    def __post_init__(self) -> None:
        if self.max_pending_ticks < 1:
            raise ValueError("max_pending_ticks must be >= 1")

    @classmethod
    def from_run(cls, cfg: RunConfig) -> PlantOptions:
        return options(cfg, "plant", cls)


# ---------------------------------------------------------------------------------------
# Plant and truth loading


def is_hifi(spec: str | None) -> bool:
    """``--plant`` names the built-in high-fidelity plant (or nothing: the default)."""
    return spec is None or spec in ("", "hifi")


def load_plant(spec: str | None, tables: Any = None) -> PlantModel:
    """The plant named by ``--plant`` (module docstring); ConfigError when it cannot be
    built. ``tables``: the high-fidelity plant's steam tables, built at start-up
    (:func:`prepare`); None: it builds them."""
    if spec is None or is_hifi(spec):
        from pipeline.plant.hifi import HifiPlant

        return HifiPlant(tables=tables)
    if Path(spec).is_file():
        from pipeline.plant import paramfile

        if paramfile.is_plant_file(spec):
            from pipeline.plant.hifi import HifiPlant

            return HifiPlant(paramfile.load(spec), tables=tables)
        try:
            from pipeline.identify.twin import FittedPlant
        except ImportError as exc:
            raise ConfigError(f"--plant {spec}: a model file needs pipeline.identify.twin "
                              f"({exc})") from None
        return FittedPlant.from_file(spec)
    module, sep, cls_name = spec.partition(":")
    if not sep or not module or not cls_name:
        raise ConfigError(f"--plant {spec!r}: expected module:Class (or a model file from "
                          "hrsg fit)")
    try:
        cls = getattr(importlib.import_module(module), cls_name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"--plant {spec}: cannot load it: {exc}") from None
    try:
        plant = cls()
    except HrsgError:
        raise
    except Exception as exc:
        raise ConfigError(f"--plant {spec}: building it with no arguments failed: "
                          f"{type(exc).__name__}: {exc}") from None
    for meth in ("reset", "step"):
        if not callable(getattr(plant, meth, None)):
            raise ConfigError(f"--plant {spec}: has no {meth}() (DESIGN section 4)")
    return plant  # type: ignore[no-any-return]


def _interp(t: list[int], f: list[float], t_ns: int) -> float:
    """Linear between rows, held beyond them."""
    i = bisect.bisect_right(t, t_ns)
    if i == 0:
        return f[0]
    if i == len(t):
        return f[-1]
    t0, t1 = t[i - 1], t[i]
    return f[i - 1] + (f[i] - f[i - 1]) * ((t_ns - t0) / (t1 - t0))


@dataclass(frozen=True)
class LeakTruth:
    """The true leak of a simulated file, by time: linear between rows, held beyond; and the
    true offset of its spray flow meter where the file has one (``meter_offset_kg_s``)."""

    t_ns: np.ndarray  # (n,) int64, increasing [UTC ns]
    leak_kg_s: np.ndarray  # (n,) float64 [kg/s]
    offset_t_ns: np.ndarray | None = None  # (m,) int64, increasing [UTC ns]; None: no column
    offset_kg_s: np.ndarray | None = None  # (m,) float64, meter reading minus true flow [kg/s]

    def __post_init__(self) -> None:
        # Python lists for the per-tick lookup (bisect: ~1 us; np.interp on scalars
        # converts the whole time array each call).
        object.__setattr__(self, "_t", [int(x) for x in self.t_ns])
        object.__setattr__(self, "_f", [float(x) for x in self.leak_kg_s])
        ot, ob = self.offset_t_ns, self.offset_kg_s
        has = ot is not None and ob is not None and len(ot) > 0
        object.__setattr__(self, "_to", [int(x) for x in ot] if has and ot is not None
                           else None)
        object.__setattr__(self, "_fo", [float(x) for x in ob] if has and ob is not None
                           else None)

    def at(self, t_ns: int) -> float:
        return _interp(self._t, self._f, t_ns)  # type: ignore[attr-defined]

    def offset_at(self, t_ns: int) -> float | None:
        """The meter offset at ``t_ns`` [kg/s]; None when the truth has none."""
        to: list[int] | None = self._to  # type: ignore[attr-defined]
        if to is None:
            return None
        return _interp(to, self._fo, t_ns)  # type: ignore[attr-defined]

    @classmethod
    def read(cls, path: str | Path) -> LeakTruth:
        """From a truth CSV (columns ``t_ns``, ``leak_kg_s``, optionally
        ``meter_offset_kg_s``; any others ignored); rows whose cells are not numbers are
        skipped, per column, as ``pandas.to_numeric(errors="coerce")`` would (read with
        :mod:`csv`: pandas costs 0.2-0.5 s to import at the twin's start). InputError when
        unusable."""
        p = str(path)
        t_l: list[int] = []
        f_l: list[float] = []
        to_l: list[int] = []
        fo_l: list[float] = []
        jo: int | None = None
        try:
            with open(p, newline="", encoding="utf-8-sig") as fh:
                rows = csv.reader(fh)
                head = next(rows, None)
                cols = [c.strip() for c in head] if head is not None else []
                if "t_ns" not in cols or "leak_kg_s" not in cols:
                    raise InputError("not a truth file: it needs the columns t_ns and "
                                     f"leak_kg_s (header: {','.join(cols) or 'none'})", file=p)
                it, jf = cols.index("t_ns"), cols.index("leak_kg_s")
                if "meter_offset_kg_s" in cols:
                    jo = cols.index("meter_offset_kg_s")
                for row in rows:
                    t = _int_cell(row[it]) if it < len(row) else None
                    if t is None:
                        continue
                    f = _float_cell(row[jf]) if jf < len(row) else None
                    if f is not None:
                        t_l.append(t)
                        f_l.append(f)
                    b = _float_cell(row[jo]) if jo is not None and jo < len(row) else None
                    if b is not None:
                        to_l.append(t)
                        fo_l.append(b)
        except FileNotFoundError:
            raise InputError("no such truth file", file=p) from None
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise InputError(f"not a truth file (t_ns, leak_kg_s): {exc}", file=p) from None
        if not t_l:
            raise InputError("truth file has no usable leak_kg_s rows", file=p)
        tt = np.array(t_l, dtype=np.int64)
        order = np.argsort(tt, kind="stable")
        ot = ob = None
        if jo is not None and to_l:
            ot = np.array(to_l, dtype=np.int64)
            oo = np.argsort(ot, kind="stable")
            ot, ob = ot[oo], np.array(fo_l, dtype=np.float64)[oo]
        return cls(tt[order], np.maximum(np.array(f_l, dtype=np.float64)[order], 0.0), ot, ob)


def _float_cell(text: str) -> float | None:
    try:
        x = float(text)
    except ValueError:
        return None
    return x if math.isfinite(x) else None


def _int_cell(text: str) -> int | None:
    try:
        return int(text)  # exact: t_ns is beyond a float's 53 bits
    except ValueError:
        x = _float_cell(text)
        return None if x is None else int(x)


def truth_for(cfg: RunConfig, opts: PlantOptions) -> LeakTruth | None:
    """The leak truth this run uses, or None."""
    if opts.truth_file is not None:
        return LeakTruth.read(opts.truth_file)
    if not opts.truth or cfg.replay is None:
        return None
    p = Path(cfg.replay.file)
    for cand in (p.with_name(p.name + ".truth.csv"), p.with_suffix(".truth.csv")):
        if cand.is_file():
            return LeakTruth.read(cand)
    return None


# ---------------------------------------------------------------------------------------
# The twin without the bus


def disturbances_of(sample: PlantSample) -> dict[str, float]:
    """The historian values a plant sees: finite numbers of usable quality."""
    q = sample.quality
    return {k: float(v) for k, v in sample.values.items()
            if v is not None and math.isfinite(v) and is_usable(q.get(k, "good"))}


def _checked(out: Any, where: str) -> dict[str, float]:
    if not isinstance(out, Mapping):
        raise PlantError(f"plant {where}() returned {type(out).__name__}, not a dict of "
                         "measured signals (DESIGN section 4)")
    res: dict[str, float] = {}
    for k, v in out.items():
        if not isinstance(k, str):
            raise PlantError(f"plant {where}() returned a non-string key {k!r}")
        try:
            res[k] = float(v)
        except (TypeError, ValueError):
            raise PlantError(f"plant {where}() returned {k} = {v!r}, not a number") from None
    return res


class TwinCore:
    """The lock-step twin of one run without the bus: disturbance tick (+ command) -> sample.

    ``first(d)`` resets the plant on the first tick; ``step(d, u_kg_s)`` advances it over
    ``[t_prev, d.t_ns)`` with the spray commanded at ``t_prev``. Both return the published
    sample. The service and ``benchmarks/control_eval.py`` both drive this.
    """

    def __init__(self, plant: PlantModel, truth: LeakTruth | None = None) -> None:
        self.plant = plant
        self.truth = truth
        self.t_ns: int | None = None  # time of the last sample produced [UTC ns]

    def _inputs(self, d: PlantSample) -> dict[str, float]:
        dist = disturbances_of(d)
        if self.truth is not None:
            dist["leak_kg_s"] = self.truth.at(d.t_ns)
            b = self.truth.offset_at(d.t_ns)
            if b is not None:
                dist["meter_offset_kg_s"] = b
        return dist

    def _call(self, t_ns: int, where: str, *args: Any) -> dict[str, float]:
        try:
            out = getattr(self.plant, where)(*args)
        except HrsgError:
            raise
        except Exception as exc:
            raise PlantError(f"plant {where}() failed at t_ns {t_ns}: "
                             f"{type(exc).__name__}: {exc}") from exc
        return _checked(out, where)

    def first(self, d: PlantSample) -> PlantSample:
        measured = self._call(d.t_ns, "reset", self._inputs(d))
        self.t_ns = d.t_ns
        return self._sample(d, measured)

    def step(self, d: PlantSample, u_kg_s: float) -> PlantSample:
        assert self.t_ns is not None, "first() comes first"
        dt_s = (d.t_ns - self.t_ns) / 1e9
        measured = self._call(d.t_ns, "step", float(u_kg_s), self._inputs(d), dt_s)
        if "u_cmd" not in measured:  # the demand the plant got is known here: the command
            measured["u_cmd"] = float(u_kg_s)
        self.t_ns = d.t_ns
        return self._sample(d, measured)

    @staticmethod
    def _sample(d: PlantSample, measured: Mapping[str, float]) -> PlantSample:
        values = dict(d.values)
        quality = dict(d.quality)
        for k, v in measured.items():
            ok = math.isfinite(v)
            values[k] = v if ok else None
            quality[k] = "good" if ok else "bad"
        return PlantSample(t_ns=d.t_ns, seq=d.seq, values=values, quality=quality,
                           source="plant")


# ---------------------------------------------------------------------------------------
# The service


class PlantService(StreamService):
    """The twin plant (module docstring)."""

    name = "plant"

    def __init__(self, cfg: RunConfig, bus: Bus, clock: Clock,
                 plant: PlantModel | None = None, tables: Any = None) -> None:
        super().__init__(cfg, bus, clock)
        self.opts = PlantOptions.from_run(cfg)
        self.twin = TwinCore(plant if plant is not None else load_plant(cfg.plant, tables),
                             truth_for(cfg, self.opts))
        self.max_pending = max(1, self.opts.max_pending_ticks)
        self._pending: deque[PlantSample] = deque()  # disturbance ticks read, not simulated
        self._u: float | None = None  # command for the last sample, once it has come
        self._dist_sub: Subscription | None = None
        self._cmd_sub: Subscription | None = None
        self._pub: Publisher | None = None

    def setup_io(self) -> None:
        self._pub = self.bus.publisher(keys.sample(self.unit))
        self._cmd_sub = self.bus.subscribe(keys.command(self.unit))
        self._dist_sub = self.bus.subscribe(keys.disturbance(self.unit))

    def close_io(self) -> None:
        for sub in (self._dist_sub, self._cmd_sub):
            if sub is not None:
                sub.close()
        if self._pub is not None:
            self._pub.close()

    def result(self) -> dict[str, Any]:
        r = super().result()
        r.update(plant=type(self.twin.plant).__module__ + ":" + type(self.twin.plant).__name__,
                 truth=self.twin.truth is not None, samples=self.processed)
        return r

    def pump(self) -> bool:
        assert self._cmd_sub is not None
        assert self._dist_sub is not None and self._pub is not None
        worked = False
        self.watch()
        while (r := self._cmd_sub.try_recv()) is not None:
            worked = True
            try:
                c = _command_dec.decode(r.payload)
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                self.reject(r.key, f"not a ControlCommand: {exc}")
                continue
            need = self.twin.t_ns
            if need is None or c.t_ns > need:
                self.reject(r.key, f"command for t_ns {c.t_ns}: no such tick simulated yet",
                            c.t_ns)
            elif c.t_ns < need or self._u is not None:
                self.reject(r.key, f"command for t_ns {c.t_ns} came after its tick was used",
                            c.t_ns)
            elif not math.isfinite(c.u_kg_s):
                self.reject(r.key, f"command u_kg_s {c.u_kg_s} is not finite", c.t_ns)
            else:
                self._u = c.u_kg_s
        while len(self._pending) < self.max_pending:
            r = self._dist_sub.try_recv()
            if r is None:
                break
            worked = True
            if (d := self.take_sample(r)) is None:
                continue
            self._last_seq, self._last_t = d.seq, d.t_ns
            self._pending.append(d)
        while self._pending:
            d = self._pending[0]
            if self.twin.t_ns is None:
                s = self.twin.first(d)
            elif self._u is not None:
                s = self.twin.step(d, self._u)
            else:
                break  # lock-step: wait for the command of the previous tick
            self._pending.popleft()
            self._u = None
            self._pub.put(encode(s))
            worked = True
            self.processed += 1
            self.last_t_ns = s.t_ns
            self.done_seq = s.seq
        return worked


def prepare(cfg: RunConfig, model: Any) -> Any:
    """The high-fidelity plant's steam tables (0.1 s to build, 0.3 s to import iapws and
    scipy), computed at start-up beside the model's identification
    (services.runtime.startup) and handed to :func:`build`, at the pressures of a plant
    file where ``--plant`` names one: None for a user's plant."""
    from pipeline.plant.hifi import HifiParams
    from pipeline.plant.steam import steam_tables

    if is_hifi(cfg.plant):
        p = HifiParams()
    else:
        from pipeline.plant import paramfile

        if cfg.plant is None or not Path(cfg.plant).is_file() or not paramfile.is_plant_file(
                cfg.plant):
            return None
        try:
            p = paramfile.load(cfg.plant)
        except HrsgError:
            return None  # the plant service reports it when it loads the file
    return steam_tables(p.p_steam_bar, p.p_spray_bar)


def build(cfg: RunConfig, bus: Bus, clock: Clock, prepared: Any = None) -> PlantService:
    """Factory of the ``plant`` stage (services.runtime.topology); ``prepared``: the steam
    tables of :func:`prepare`."""
    return PlantService(cfg, bus, clock, tables=prepared)
