"""Unseen-plant evaluation (issue 15): leak detection and control on random plants nobody
tuned on, through the path a new user runs.

    .venv/bin/python benchmarks/unseen.py --plants 10                   # quick look
    .venv/bin/python benchmarks/unseen.py --plants 100 --jobs 2         # the issue's sample
    .venv/bin/python benchmarks/unseen.py --plants 20 --cases leak-small --verbose
    .venv/bin/python benchmarks/unseen.py --plants 30 --first-seed 0    # TUNING seeds
    .venv/bin/python benchmarks/unseen.py --plants 3 --keep runs/unseen --json out.json

**Seeds.** Each case is ``pipeline.scenarios.randomized.case(seed)``: a whole random unit
(every high-fidelity plant parameter, the valve's characteristic family and operating band,
transport delay, meter noise and offset, leaks, load ramps, export period and archive;
ranges in that module's docstring). Seeds below 1,000 are TUNING seeds: tune the detector
and the controller on them (``--first-seed 0``). Seeds from 10,000 are REPORTING seeds,
never tuned on: the default (``--first-seed 10000``), and the only ones whose figures
answer the issue. 1,000-9,999 are reserved and refused. The report prints the seeds it
ran and a SHA-256 of the cases, so two reports on the same seeds can be shown to be about
the same plants. Kinds follow ``seed % 10`` (any ten consecutive seeds hold 2 leaks of
0.35-0.7 kg/s, 2 of 0.15-0.35 kg/s, 3 healthy runs, 2 meter offsets, 1 leak with an
offset); ``--cases KIND`` walks the seeds from ``--first-seed`` and keeps N of that kind.

**Per case** (a worker of the ``--jobs`` process pool):

1. simulate it in closed loop with the plant's DCS and write it like ``hrsg simulate``
   (long CSV, its tag map, ``FILE.truth.csv`` with the true leak and meter offset), and
   ``FILE.plant.toml``, the case's plant (``pipeline.plant.paramfile``);
2. shadow: ``services.pipeline_run.run_replay`` on the export with its tag map and nothing
   else (the default ``hrsg replay FILE --afap --record RUN.mcap``: the model identified
   from the file's first 6 h, every service), then its ``leak`` stream is scored;
3. twin: the same file in closed loop on the case's own plant, ``hrsg replay FILE --mode
   twin --plant FILE.plant.toml --controller proposed`` and ``--controller baseline``
   (the model the shadow run identified from the same file is reused: identification
   does not depend on the mode), scored by ``hrsg analyze``'s own KPIs
   (``pipeline.report.analysis``, on the twin's measured SH outlet).

**Definitions** (ticks are the export's own period):

- onset: the case's leak onset; confirmed within X s: the first tick at or after the onset
  where the ``leak`` stream turns ``confirmed`` (a rising edge) is at most X s after it. An
  alarm already confirmed before the onset (latched: nobody acknowledges in a replay) is a
  false alarm, and the leak counts as confirmed only by a new rising edge;
- size error: ``|leak_kg_s - f| / f`` on the last tick at most 600 s after the onset (f the
  true leak), whatever the state (0 reported when nothing was found: 100 %);
- false alarm: a rising edge to ``confirmed`` while the true leak is 0; the goal counts
  them over the healthy cases' hours;
- meter offset reported: cause ``meter_offset`` on at least half of the ticks from 600 s
  after the offset's onset to the end; never confirmed: no ``confirmed`` tick at all (the
  case has no leak);
- RMSE of ``T_sh_out - T_sp`` where spray can act (every tick but those with the
  controller's valve shut and the outlet below setpoint, which no spray can lift: a shut
  band, a leak through a shut valve; ``benchmarks/control_eval.py``'s RMSE*), proposed vs
  baseline: reduction ``1 - proposed / baseline`` per plant; the whole run's as info;
- peak overshoot at 6 MW/min: ``max(0, T_sh_out - T_sp)`` from the start of each 6 MW/min
  up-ramp to 20 min after its end, the largest per case, over the cases that have one;
- valve travel ``sum |du|`` and reversals (0.05 kg/s hysteresis) of the controller's
  command, per plant; ratio proposed / baseline;
- max temperature: the highest SH outlet of any twin run.

The leak goals count the two leak kinds (``leak-large``, ``leak-small``); a leak with a meter
offset is reported beside them (info), as are the false alarms in the leak-free hours of the
fault cases and each offset sign.

Each goal line prints PASS or FAIL with its figure and sample (``[n = ...]``); TOO FEW
where the figure meets the goal but the sample is smaller than the goal asks (200 healthy
hours). With N < 100 the header says the sample is not the issue's. ``--verbose``: one line
per case (what it is, what the detector and the twin did), for investigating failures;
``--keep DIR``: keep each case's files (export, tag map, truth, plant file, MCAPs) under
``DIR/case-SEED/``, so ``hrsg replay`` / ``hrsg analyze`` can be rerun on it; ``--json``:
the raw per-case results. The estimated wall time is printed before the run (from this
machine's measured costs), the measured one after, with what N = 100 would take.
A benchmark: prints figures, asserts nothing; exit status 0 unless it could not run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import multiprocessing as mp
import os
import shutil
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks import runs  # noqa: E402
from pipeline.scenarios import randomized  # noqa: E402

# Goals of the issue's "Must show" list.
N_ISSUE = 100
HEALTHY_HOURS_GOAL = 200.0
HH_C = 523.0
# Cost model of one case, fitted on a --plants 10 run on this machine (2 cores, shared by
# several sessions, 2 jobs), for the estimate printed before a run: simulation and export
# per simulated hour, and per pipeline run (shadow, twin proposed, twin baseline) a fixed
# part plus a part per exported tick.
COST_SIM_S_PER_H = 0.95
COST_RUN_FIXED_S = 8.0
COST_RUN_S_PER_TICK = 0.0023
COST_CASE_FIXED_S = 2.0
# Mean run length of each kind [h] (randomized's ranges: a leak's onset in or after the
# 6 h window, the run 1-2 h longer, at least 3 h).
EXPECTED_HOURS = {"leak-large": 6.5, "leak-small": 6.5, "healthy": 8.0, "meter-offset": 5.8,
                  "leak-offset": 7.5}


# ---------------------------------------------------------------------------------------
# Seeds


def seeds_for(n: int, first: int, kind: str | None) -> list[int]:
    """``n`` seeds from ``first`` (only those of ``kind`` when given), inside one range."""
    if n < 1:
        raise ValueError("--plants must be >= 1")
    if first < 0 or (randomized.TUNING_SEEDS.stop <= first < randomized.FIRST_REPORTING_SEED):
        raise ValueError(f"--first-seed {first}: seeds {randomized.TUNING_SEEDS.stop:,}"
                         f"-{randomized.FIRST_REPORTING_SEED - 1:,} are reserved (tune below "
                         f"{randomized.TUNING_SEEDS.stop:,}, report from "
                         f"{randomized.FIRST_REPORTING_SEED:,})")
    out: list[int] = []
    s = first
    while len(out) < n:
        if kind is None or randomized.kind_of(s) == kind:
            out.append(s)
        s += 1
    if first < randomized.TUNING_SEEDS.stop and out[-1] >= randomized.TUNING_SEEDS.stop:
        raise ValueError(f"{n} cases from seed {first} run past the tuning seeds "
                         f"(< {randomized.TUNING_SEEDS.stop:,})")
    return out


def seed_ranges(seeds: Sequence[int]) -> str:
    """``10000-10009, 10020`` for a sorted list."""
    parts: list[str] = []
    ordered = sorted(seeds)
    a = b = ordered[0]
    for s in ordered[1:]:
        if s == b + 1:
            b = s
            continue
        parts.append(f"{a}" if a == b else f"{a}-{b}")
        a = b = s
    parts.append(f"{a}" if a == b else f"{a}-{b}")
    return ", ".join(parts)


# ---------------------------------------------------------------------------------------
# One case (in a worker process)


@dataclass(frozen=True)
class Job:
    seed: int
    keep: str | None  # keep the case's files under this folder
    shadow: bool = True
    twin: bool = True


def _rising(confirmed: Any) -> Any:
    import numpy as np

    c = np.asarray(confirmed, dtype=bool)
    return c & ~np.concatenate(([False], c[:-1]))


def score_leak(c: randomized.Case, t_s: Any, state: Any, cause: Any, size: Any
               ) -> dict[str, Any]:
    """The leak stream of one shadow run against the case's truth (module docstring)."""
    import numpy as np

    t = np.asarray(t_s, dtype=np.float64)
    conf = np.asarray(state) == "confirmed"
    rise = _rising(conf)
    f_true = np.zeros(len(t))
    if c.leak_onset_s is not None:
        f_true = c.leak_kg_s * np.clip((t - c.leak_onset_s) / max(c.leak_rise_s, 1e-9), 0, 1)
    free = f_true <= 0.0
    out: dict[str, Any] = {
        "ticks": len(t),
        "false_alarms": int(np.sum(rise & free)),
        "leak_free_h": float(np.sum(free)) * c.period_s / 3600.0,
        "suspected_ticks": int(np.sum(np.asarray(state) == "suspected")),
        "confirmed_ticks": int(np.sum(conf)),
        "causes": {str(k): int(v) for k, v in zip(*np.unique(np.asarray(cause, dtype=str),
                                                            return_counts=True), strict=True)},
    }
    if c.leak_onset_s is not None:
        on = c.leak_onset_s
        pre = t < on
        out["confirmed_before_onset"] = bool(np.any(conf & pre))
        after = np.flatnonzero(rise & ~pre)
        out["delay_s"] = float(t[after[0]] - on) if len(after) else None
        k = np.flatnonzero(t <= on + 600.0)
        k10 = int(k[-1]) if len(k) else 0
        reported = float(size[k10]) if math.isfinite(float(size[k10])) else 0.0
        f10 = c.leak_kg_s * min(max((t[k10] - on) / max(c.leak_rise_s, 1e-9), 0.0), 1.0)
        out["size_kg_s"] = reported
        out["size_err"] = abs(reported - c.leak_kg_s) / c.leak_kg_s if f10 > 0 else None
        out["in_id_window"] = on < randomized.ID_WINDOW_H * 3600.0
    if c.offset_onset_s is not None:
        on = c.offset_onset_s
        settled = t >= on + 600.0
        is_off = np.asarray(cause) == "meter_offset"
        first = np.flatnonzero(is_off & (t >= on))
        out["offset_share"] = float(np.mean(is_off[settled])) if settled.any() else None
        out["offset_first_s"] = float(t[first[0]] - on) if len(first) else None
        out["offset_confirmed"] = bool(np.any(conf & (t >= on)))
        out["unresolved_share"] = float(np.mean(np.asarray(cause)[settled] == "unresolved")
                                        ) if settled.any() else None
    return out


def score_twin(c: randomized.Case, mcap: Path, truth: Path) -> dict[str, Any]:
    """``hrsg analyze``'s KPIs of one twin run, plus the overshoot at 6 MW/min ramps."""
    import numpy as np

    from pipeline.report.analysis import analyze
    from services.storage.runlog import read_run, read_truth

    a = analyze(read_run(mcap), truth=read_truth(truth))
    k = a.kpis
    T, sp, u = a.series.get("T_sh_out"), a.series.get("T_sp"), a.series.get("u_adv")
    over: float | None = None
    rmse_act: float | None = None
    if T is not None and sp is not None:
        ts = (T.t_ns - c.start_ns) / 1e9
        e = T.y - sp.y
        if u is not None:  # where spray can act: not shut with the outlet below setpoint
            act = np.isfinite(e) & ~((u.y <= 1e-6) & (e < 0))
            rmse_act = float(np.sqrt(np.mean(e[act] ** 2))) if act.any() else None
        for t0, t1, rate, _ in c.up_ramps():
            if abs(rate - 6.0) > 1e-9:
                continue
            w = (ts >= t0) & (ts <= t1 + 1200.0) & np.isfinite(e)
            if w.any():
                over = max(over or 0.0, max(0.0, float(np.max(e[w]))))
    return {"rmse_c": k.get("rmse_c"), "rmse_act_c": rmse_act,
            "peak_temp_c": k.get("peak_temp_c"),
            "peak_overshoot_c": k.get("peak_overshoot_c"),
            "time_above_hh_s": k.get("time_above_hh_s"),
            "travel_kg_s": k.get("valve_travel_kg"), "reversals": k.get("valve_reversals"),
            "overshoot_6mw_c": over, "notes": list(a.notes)}


def _events(ev: Any, kinds: Sequence[str]) -> list[str]:
    """Texts of the events of these kinds (an ``event`` table)."""
    if ev is None or "kind" not in ev.columns:
        return []
    return [f"{r.kind}: {r.text}" for r in ev.itertuples() if r.kind in kinds]


def evaluate(job: Job) -> dict[str, Any]:
    """Simulate, export, replay in shadow and in the twin; every figure of one case."""
    t_start = time.perf_counter()
    res: dict[str, Any] = {"seed": job.seed, "errors": []}
    folder = Path(job.keep) / f"case-{job.seed}" if job.keep else Path(
        tempfile.mkdtemp(prefix=f"hrsg-unseen-{job.seed}-"))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        _evaluate(job, folder, res)
    except Exception as exc:  # reported per case, never dropped
        res["errors"].append(f"{type(exc).__name__}: {exc}")
        res["traceback"] = traceback.format_exc(limit=6)
    finally:
        if not job.keep:
            shutil.rmtree(folder, ignore_errors=True)
    res["wall_s"] = time.perf_counter() - t_start
    return res


DECLARED: dict[str, tuple[str, ...]] = {"shadow": runs.FULL, "twin": runs.TWIN}


def declared_runs(csv: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    shadow = shadow_config(csv, Path("shadow.mcap"))
    return {"shadow": shadow,
            "twin": twin_config(shadow, Path(f"{csv}.plant.toml"), "proposed", Path("t.mcap"))}


def shadow_config(csv: Path, out: Path) -> Any:
    """The shadow run on the case's export (the model identified from its first 6 h)."""
    return runs.run_config(csv, DECLARED["shadow"], out=out, command_line=(
        "hrsg", "replay", csv.name, "--afap", "--record", out.name,
        *runs.cli_services(DECLARED["shadow"])))


def twin_config(prepared: Any, plant_file: Path, ctrl: str, out: Path) -> Any:
    """The closed loop on the case's own plant, with the model the shadow run prepared."""
    from services.runtime.config import RecordOptions

    csv = Path(prepared.replay.file)
    cfg = replace(prepared, mode="twin", plant=str(plant_file), controller=ctrl,
                  record=RecordOptions(out=str(out)), run_id="",
                  command_line=("hrsg", "replay", csv.name, "--afap", "--mode", "twin",
                                "--plant", plant_file.name, "--controller", ctrl,
                                "--record", out.name, *runs.cli_services(DECLARED["twin"])))
    return runs.with_services(cfg, DECLARED["twin"])


def _evaluate(job: Job, folder: Path, res: dict[str, Any]) -> None:
    from pipeline.errors import HrsgError
    from pipeline.plant import paramfile
    from pipeline.scenarios.export import write_export
    from services.runtime.pipeline_run import prepare, run_replay
    from services.storage.runlog import read_run

    t0 = time.perf_counter()
    c = randomized.case(job.seed)
    res.update(kind=c.kind, hours=c.hours, describe=c.describe(), period_s=c.period_s,
               leak_kg_s=c.leak_kg_s, leak_onset_s=c.leak_onset_s, offset_kg_s=c.offset_kg_s,
               offset_onset_s=c.offset_onset_s, attempts=c.attempts,
               case_sha256=hashlib.sha256(json.dumps(c.as_dict(), sort_keys=True).encode()
                                          ).hexdigest())
    result = randomized.simulate(c)
    csv = folder / f"case-{job.seed}.csv"
    write_export(result, csv, command=f"benchmarks/unseen.py case {job.seed}",
                 archive=c.archive())
    plant_file = folder / f"case-{job.seed}.csv.plant.toml"
    paramfile.write(plant_file, c.plant, {"case_seed": job.seed, "kind": c.kind,
                                          "made_by": "benchmarks/unseen.py"})
    (folder / f"case-{job.seed}.json").write_text(json.dumps(c.as_dict(), indent=1))
    band = randomized.band_of(c, result)
    u = result.truth["u_cmd_kg_s"]
    res["band_kg_s"] = band
    e = result.measured["T_sh_out"] - result.truth["T_sp"]  # the DCS's own run, 1 s ticks
    res["sim_rmse_c"] = float((e * e).mean() ** 0.5)
    if c.leak_onset_s is not None:
        res["valve_at_onset"] = "shut" if float(u[int(c.leak_onset_s)]) <= 1e-6 else "open"
    res["sim_s"] = time.perf_counter() - t0
    truth = Path(f"{csv}.truth.csv")

    base = shadow_config(csv, folder / "shadow.mcap")
    try:  # the model once, as hrsg replay resolves it (identified from the first 6 h)
        prepared, source = prepare(base)
    except HrsgError as exc:
        res["errors"].append(f"model: {exc}")
        return
    if source is not None:
        source.close()  # each run opens its own
    if job.shadow:
        t1 = time.perf_counter()
        try:
            run_replay(prepared, quiet=True)
            run = read_run(folder / "shadow.mcap", streams={"leak", "event"})
            lk = run.table("leak")
            if lk is None:
                res["errors"].append("shadow: no leak stream recorded")
            else:
                t_s = (lk["t_ns"].to_numpy() - c.start_ns) / 1e9
                res["leak"] = score_leak(c, t_s, lk["state"].to_numpy(dtype=str),
                                         lk["cause"].to_numpy(dtype=str),
                                         lk["leak_kg_s"].to_numpy(dtype=float))
            res["model_events"] = _events(run.table("event"), ("model.ready", "leak.setup"))
        except HrsgError as exc:
            res["errors"].append(f"shadow: {exc}")
        res["shadow_s"] = time.perf_counter() - t1
    if job.twin:
        for ctrl in ("proposed", "baseline"):
            t1 = time.perf_counter()
            out = folder / f"twin-{ctrl}.mcap"
            cfg = twin_config(prepared, plant_file, ctrl, out)
            try:
                run_replay(cfg, quiet=True)
                res[f"twin_{ctrl}"] = score_twin(c, out, truth)
            except HrsgError as exc:
                res["errors"].append(f"twin {ctrl}: {exc}")
            res[f"twin_{ctrl}_s"] = time.perf_counter() - t1


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


# ---------------------------------------------------------------------------------------
# The report


@dataclass
class Goal:
    text: str  # the goal as the issue states it
    figure: str  # what was measured
    ok: bool | None  # None: no sample at all
    n: int  # sample size
    too_few: bool = False  # the figure meets the goal, the sample is short of it

    def line(self) -> str:
        verdict = ("FAIL" if self.ok is False else "NO DATA" if self.ok is None else
                   "TOO FEW" if self.too_few else "PASS")
        return f"  {verdict:<8s}{self.text}: {self.figure} [n = {self.n}]"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def _p(xs: Sequence[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(xs, dtype=float), q))


@dataclass
class Report:
    results: list[dict[str, Any]]
    goals: list[Goal] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)


def leak_goals(rs: list[dict[str, Any]]) -> tuple[list[Goal], list[str]]:
    goals: list[Goal] = []
    info: list[str] = []

    def of(kind: str) -> list[dict[str, Any]]:
        return [r for r in rs if r.get("kind") == kind]

    for kind, within, med_goal, p90_goal, share_goal, label in (
            ("leak-large", 120.0, 0.15, 0.25, 0.95, "leaks >= 0.35 kg/s"),
            ("leak-small", 600.0, 0.30, None, 0.90, "leaks 0.15-0.35 kg/s")):
        cs = of(kind)
        if not cs:
            continue
        scored = [r for r in cs if "leak" in r]
        hit = [r for r in scored if r["leak"].get("delay_s") is not None
               and r["leak"]["delay_s"] <= within]
        share = len(hit) / len(cs)
        goals.append(Goal(f"{label} confirmed within {within:.0f} s of onset (>= "
                          f"{100 * share_goal:.0f} %)", f"{len(hit)}/{len(cs)} = "
                          f"{_pct(share)}", share >= share_goal, len(cs)))
        errs = [r["leak"]["size_err"] if r["leak"].get("size_err") is not None else 1.0
                for r in scored]
        errs += [1.0] * (len(cs) - len(scored))  # a case that did not run: no size
        med = statistics.median(errs)
        goals.append(Goal(f"{label} median size error (<= {100 * med_goal:.0f} %)",
                          _pct(med), med <= med_goal, len(cs)))
        if p90_goal is not None:
            p90 = _p(errs, 90)
            goals.append(Goal(f"{label} 90th percentile size error (<= "
                              f"{100 * p90_goal:.0f} %)", _pct(p90), p90 <= p90_goal, len(cs)))
        inw = [r for r in scored if r["leak"].get("in_id_window")]
        inw_hit = [r for r in inw if r in hit]
        before = [r for r in scored if r["leak"].get("confirmed_before_onset")]
        delays = [r["leak"]["delay_s"] for r in scored if r["leak"].get("delay_s") is not None]
        shut = [r for r in scored if r.get("valve_at_onset") == "shut"]
        info.append(f"  info    {label}: onset inside the 6 h identification window "
                    f"{len(inw_hit)}/{len(inw)} confirmed in time, after it "
                    f"{len(hit) - len(inw_hit)}/{len(scored) - len(inw)}; valve shut at "
                    f"onset {len([r for r in shut if r in hit])}/{len(shut)}; confirmed "
                    f"before the onset {len(before)}; delay median "
                    f"{statistics.median(delays):.0f} s" if delays else
                    f"  info    {label}: never confirmed after an onset")
    healthy = of("healthy")
    if healthy:
        fa = sum(r["leak"]["false_alarms"] for r in healthy if "leak" in r)
        hours = sum(r["leak"]["leak_free_h"] for r in healthy if "leak" in r)
        missing = len([r for r in healthy if "leak" not in r])
        goals.append(Goal(f"0 confirmed false alarms over >= {HEALTHY_HOURS_GOAL:.0f} h of "
                          "healthy plants", f"{fa} in {hours:.0f} h"
                          + (f" ({missing} cases did not run)" if missing else ""),
                          fa == 0 and not missing, len(healthy),
                          too_few=hours < HEALTHY_HOURS_GOAL))
    offs = of("meter-offset")
    if offs:
        scored = [r for r in offs if "leak" in r]
        conf = [r for r in scored if r["leak"].get("confirmed_ticks", 0) > 0]
        goals.append(Goal("meter offsets 0.25-0.4 kg/s never confirmed as a leak",
                          f"{len(conf)}/{len(offs)} confirmed", not conf
                          and len(scored) == len(offs), len(offs)))
        told = [r for r in scored if (r["leak"].get("offset_share") or 0.0) >= 0.5]
        share = len(told) / len(offs)
        goals.append(Goal("meter offsets reported as meter_offset (>= 80 %)",
                          f"{len(told)}/{len(offs)} = {_pct(share)}", share >= 0.8, len(offs)))
        for sign, name in ((1.0, "positive (reads high, like a leak)"),
                           (-1.0, "negative (reads low)")):
            part = [r for r in scored if math.copysign(1.0, r["offset_kg_s"]) == sign]
            if part:
                t_ = [r for r in part if r in told]
                c_ = [r for r in part if r in conf]
                z = [r for r in part if r["offset_onset_s"] == 0.0]
                info.append(f"  info    meter offsets {name}: reported {len(t_)}/{len(part)},"
                            f" confirmed {len(c_)}; present from the start in {len(z)}")
    both = of("leak-offset")
    if both:
        scored = [r for r in both if "leak" in r]
        hit = [r for r in scored if r["leak"].get("delay_s") is not None and
               r["leak"]["delay_s"] <= (120.0 if r["leak_kg_s"] >= 0.35 else 600.0)]
        errs = [r["leak"]["size_err"] for r in scored if r["leak"].get("size_err") is not None]
        info.append(f"  info    leak + meter offset: confirmed in time (120 s >= 0.35 kg/s, "
                    f"600 s below) {len(hit)}/{len(both)}; size error median "
                    f"{_pct(statistics.median(errs)) if errs else '-'}")
    pre = [r for r in rs if r.get("kind") != "healthy" and "leak" in r]
    if pre:
        fa = sum(r["leak"]["false_alarms"] for r in pre)
        h = sum(r["leak"]["leak_free_h"] for r in pre)
        info.append(f"  info    confirmed false alarms in the leak-free hours of the other "
                    f"cases: {fa} in {h:.0f} h")
    return goals, info


def control_goals(rs: list[dict[str, Any]]) -> tuple[list[Goal], list[str]]:
    goals: list[Goal] = []
    info: list[str] = []
    pairs = [(r["twin_proposed"], r["twin_baseline"]) for r in rs
             if "twin_proposed" in r and "twin_baseline" in r]
    n_all = len([r for r in rs if "twin_proposed_s" in r or "twin_baseline_s" in r])
    if not pairs:
        if n_all:
            goals.append(Goal("closed loop on the twin", "no twin run completed", None, 0))
        return goals, info
    def reductions(key: str) -> list[float]:
        red = [1.0 - p[key] / b[key] for p, b in pairs if p.get(key) is not None
               and b.get(key)]
        return red + [-math.inf] * (n_all - len(red))  # a twin that did not run: none

    red = reductions("rmse_act_c")
    red_all = reductions("rmse_c")
    med = statistics.median(red)
    goals.append(Goal("RMSE >= 65 % lower than baseline in the median (where spray can act)",
                      _pct(med), med >= 0.65, n_all))
    share40 = sum(1 for x in red if x >= 0.40) / len(red)
    goals.append(Goal("RMSE >= 40 % lower in >= 90 % of plants (where spray can act)",
                      _pct(share40), share40 >= 0.90, n_all))
    info.append("  info    where spray can act: every tick but those with the valve shut and "
                "the outlet below setpoint (no spray can lift it), as benchmarks/"
                "control_eval.py's RMSE*; over the whole run: median "
                f"{_pct(statistics.median(red_all))}, >= 40 % lower in "
                f"{_pct(sum(1 for x in red_all if x >= 0.40) / len(red_all))} of plants")
    over = [p["overshoot_6mw_c"] for p, _ in pairs if p["overshoot_6mw_c"] is not None]
    over_b = [b["overshoot_6mw_c"] for _, b in pairs if b["overshoot_6mw_c"] is not None]
    if over:
        m = statistics.median(over)
        goals.append(Goal("peak overshoot at 6 MW/min <= 1.5 degC in the median (proposed)",
                          f"{m:.2f} degC (baseline {statistics.median(over_b):.2f}; worst "
                          f"{max(over):.2f})", m <= 1.5, len(over)))
    else:
        goals.append(Goal("peak overshoot at 6 MW/min <= 1.5 degC (proposed)",
                          "no case with a 6 MW/min ramp", None, 0))
    ratios = [p["travel_kg_s"] / b["travel_kg_s"] for p, b in pairs
              if p["travel_kg_s"] is not None and b["travel_kg_s"]]
    if ratios:
        mr = statistics.median(ratios)
        rev_p = [p["reversals"] for p, _ in pairs if p["reversals"] is not None]
        rev_b = [b["reversals"] for _, b in pairs if b["reversals"] is not None]
        goals.append(Goal("valve travel at most 1.5x the baseline's (median of the per-plant "
                          "ratio)", f"{mr:.2f}x (p90 {_p(ratios, 90):.2f}x, max "
                          f"{max(ratios):.2f}x); reversals median {statistics.median(rev_p):.0f}"
                          f" vs {statistics.median(rev_b):.0f}", mr <= 1.5, len(ratios)))
    peaks = [p["peak_temp_c"] for p, _ in pairs if p["peak_temp_c"] is not None]
    peaks_b = [b["peak_temp_c"] for _, b in pairs if b["peak_temp_c"] is not None]
    if peaks:
        goals.append(Goal(f"never above {HH_C:g} degC (proposed)", f"max {max(peaks):.2f} degC "
                          f"(baseline max {max(peaks_b):.2f})", max(peaks) <= HH_C,
                          len(peaks)))
    same = [r["twin_baseline"]["rmse_c"] / r["sim_rmse_c"] for r in rs if "twin_baseline" in r
            and r["twin_baseline"]["rmse_c"] is not None and r.get("sim_rmse_c")]
    if same:
        info.append(f"  info    the twin's baseline against the simulated DCS run on the same "
                    f"plant (1 s ticks): RMSE ratio median {statistics.median(same):.2f} "
                    f"(min {min(same):.2f}, max {max(same):.2f}; the twin runs at the "
                    "export's period, on the archived disturbances)")
    rm_p = [p["rmse_c"] for p, _ in pairs if p["rmse_c"] is not None]
    rm_b = [b["rmse_c"] for _, b in pairs if b["rmse_c"] is not None]
    info.append(f"  info    RMSE median proposed {statistics.median(rm_p):.2f} degC, baseline "
                f"{statistics.median(rm_b):.2f} degC (whole run); reduction where spray can "
                f"act: p10 {_pct(_p(red, 10))}, worst {_pct(min(red))}")
    return goals, info


def case_line(r: dict[str, Any]) -> str:
    """One line per case (``--verbose``)."""
    s = f"{r['seed']} {r.get('kind', '?'):<12s}"
    if r.get("errors"):
        s += " ERROR " + "; ".join(r["errors"])
    lk = r.get("leak")
    if r.get("leak_onset_s") is not None:
        s += (f" leak {r['leak_kg_s']:.2f}@{r['leak_onset_s'] / 3600:.2f}h"
              f"({'in' if r['leak_onset_s'] < 6 * 3600 else 'after'} window, valve "
              f"{r.get('valve_at_onset', '?')})")
        if lk is not None:
            d = lk.get("delay_s")
            s += (f" confirmed {'never' if d is None else f'+{d:.0f} s'}"
                  f"{' (and before onset)' if lk.get('confirmed_before_onset') else ''}"
                  f", size {lk.get('size_kg_s', 0):.2f} ({_pct(lk.get('size_err'))})")
    if r.get("offset_onset_s") is not None:
        no_leak = r.get("leak_onset_s") is None  # confirmed is then a false leak alarm
        s += f" offset {r['offset_kg_s']:+.2f}@{r['offset_onset_s'] / 3600:.2f}h"
        if lk is not None:
            first = lk.get("offset_first_s")
            s += (f" meter_offset on {_pct(lk.get('offset_share'))} (first "
                  f"{'never' if first is None else f'+{first:.0f} s'}), unresolved "
                  f"{_pct(lk.get('unresolved_share'))}"
                  f"{', CONFIRMED' if lk.get('offset_confirmed') and no_leak else ''}")
    if lk is not None:
        s += f" FA {lk['false_alarms']} in {lk['leak_free_h']:.1f} h"
    p, b = r.get("twin_proposed"), r.get("twin_baseline")
    if p and b and p["rmse_c"] is not None and b["rmse_c"]:
        tr = (p["travel_kg_s"] / b["travel_kg_s"]) if b["travel_kg_s"] else math.nan
        o = p["overshoot_6mw_c"]
        pa, ba = p.get("rmse_act_c"), b.get("rmse_act_c")
        act = (f", where spray acts {pa:.2f} vs {ba:.2f} ({_pct(1 - pa / ba)} lower)"
               if pa is not None and ba else "")
        s += (f" | twin RMSE {p['rmse_c']:.2f} vs {b['rmse_c']:.2f} (sim DCS "
              f"{r.get('sim_rmse_c', math.nan):.2f}){act}, travel x{tr:.2f}, peak "
              f"{p['peak_temp_c']:.1f}" + (f", overshoot@6 {o:.2f}" if o is not None else ""))
    band = r.get("band_kg_s")
    if band:
        s += f" | band {band[0]:.2f}-{band[1]:.2f} kg/s"
    s += f" | {r.get('period_s', 0):g} s export, {r.get('wall_s', 0):.0f} s"
    return s


def report(results: list[dict[str, Any]], seeds: Sequence[int], jobs: int, wall_s: float,
           verbose: bool) -> None:
    first = min(seeds)
    tuning = first < randomized.TUNING_SEEDS.stop
    n = len(results)
    kinds: dict[str, int] = {}
    for r in results:
        kinds[r.get("kind", "?")] = kinds.get(r.get("kind", "?"), 0) + 1
    sha = hashlib.sha256("".join(r.get("case_sha256", "?") for r in
                                 sorted(results, key=lambda r: r["seed"])).encode()).hexdigest()
    print(f"\nunseen-plant evaluation: {n} cases, "
          f"{'TUNING seeds (not a report)' if tuning else 'REPORTING seeds, never tuned on'}"
          f" {seed_ranges(seeds)}")
    print(f"  kinds: {', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))}; "
          f"{sum(r.get('hours', 0) for r in results):.0f} h simulated; cases SHA-256 "
          f"{sha[:16]}")
    if n < N_ISSUE:
        print(f"  N = {n} < {N_ISSUE}: a quick look, not the issue's sample")
    errors = [r for r in results if r.get("errors")]
    if errors:
        print(f"  {len(errors)} case(s) with errors (counted as failures): "
              + "; ".join(f"{r['seed']}: {r['errors'][0]}" for r in errors[:5]))
    if verbose:
        print("\nPer case:")
        for r in sorted(results, key=lambda r: r["seed"]):
            print("  " + case_line(r))
    print("\nLeak detection: the default hrsg replay path, no per-case hints (shadow)")
    g, info = leak_goals(results)
    for x in g:
        print(x.line())
    for line in info:
        print(line)
    print("\nClosed loop on the twin with each case's own plant (--plant FILE.plant.toml), "
          "proposed vs baseline")
    g2, info2 = control_goals(results)
    for x in g2:
        print(x.line())
    for line in info2:
        print(line)
    walls = [r["wall_s"] for r in results]
    per = statistics.fmean(walls)
    parts = {k: statistics.fmean([r.get(k, 0.0) for r in results]) for k in
             ("sim_s", "shadow_s", "twin_proposed_s", "twin_baseline_s")}
    print(f"\nWall time: {wall_s:.0f} s for {n} cases with {jobs} job(s); a case takes "
          f"{per:.0f} s on average (simulate + export {parts['sim_s']:.0f} s, shadow "
          f"{parts['shadow_s']:.0f} s, twin proposed {parts['twin_proposed_s']:.0f} s, "
          f"baseline {parts['twin_baseline_s']:.0f} s), min {min(walls):.0f}, max "
          f"{max(walls):.0f}")
    print(f"  N = {N_ISSUE} would take about {per * N_ISSUE / jobs / 60:.0f} min with "
          f"{jobs} job(s) on this machine (the same kind mix: seeds cycle every 10)")


def estimate_s(seeds: Sequence[int], jobs: int, shadow: bool, twin: bool) -> float:
    """Wall time before the run, from the cost model (module constants) and the average
    case of each kind (drawing every case here would itself take a second each)."""
    mean_ticks_per_s = statistics.fmean(1.0 / p for p in randomized.PERIODS_S)
    total = 0.0
    for s in seeds:
        hours = EXPECTED_HOURS[randomized.kind_of(s)]
        runs = (1 if shadow else 0) + (2 if twin else 0)
        ticks = hours * 3600.0 * mean_ticks_per_s
        total += (COST_CASE_FIXED_S + COST_SIM_S_PER_H * hours
                  + runs * (COST_RUN_FIXED_S + COST_RUN_S_PER_TICK * ticks))
    return total / max(jobs, 1)


def run_all(jobs_list: list[Job], jobs: int, on_done: Callable[[dict[str, Any]], None]
            ) -> list[dict[str, Any]]:
    results: list[dict[str, Any]] = []
    if jobs <= 1:
        for j in jobs_list:
            r = evaluate(j)
            results.append(r)
            on_done(r)
        return results
    ctx = mp.get_context("spawn")  # no fork of a process that may hold threads
    with ctx.Pool(jobs, initializer=_worker_init, maxtasksperchild=8) as pool:
        for r in pool.imap_unordered(evaluate, jobs_list, chunksize=1):
            results.append(r)
            on_done(r)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", type=int, default=10, metavar="N",
                    help="number of random plants (default 10; the issue asks N >= 100)")
    ap.add_argument("--first-seed", type=int, default=randomized.FIRST_REPORTING_SEED,
                    help="first seed (default 10000: reporting seeds; below 1000: tuning)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--cases", choices=randomized.KINDS, default=None, metavar="KIND",
                    help=f"one kind only: {', '.join(randomized.KINDS)}")
    ap.add_argument("--verbose", action="store_true", help="one line per case")
    ap.add_argument("--json", type=Path, default=None, metavar="OUT",
                    help="write the raw per-case results here")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR",
                    help="keep each case's files under DIR/case-SEED/")
    ap.add_argument("--no-twin", action="store_true", help="leak detection only")
    ap.add_argument("--no-shadow", action="store_true", help="closed loop only")
    a = ap.parse_args(argv)
    try:
        seeds = seeds_for(a.plants, a.first_seed, a.cases)
    except ValueError as exc:
        ap.error(str(exc))  # exit status 2
    if a.jobs < 1:
        ap.error("--jobs must be >= 1")
    jobs = min(a.jobs, len(seeds))
    t0 = time.perf_counter()
    est = estimate_s(seeds, jobs, not a.no_shadow, not a.no_twin)
    print(f"{len(seeds)} cases, seeds {seed_ranges(seeds)}, {jobs} job(s): estimated "
          f"{est / 60:.0f} min on this machine", flush=True)
    keep = str(a.keep.resolve()) if a.keep else None
    job_list = [Job(s, keep, shadow=not a.no_shadow, twin=not a.no_twin) for s in seeds]
    done = 0

    def on_done(r: dict[str, Any]) -> None:
        nonlocal done
        done += 1
        el = time.perf_counter() - t0
        eta = el / done * (len(seeds) - done)
        err = f" ERROR {r['errors'][0]}" if r.get("errors") else ""
        print(f"  [{done}/{len(seeds)}] case {r['seed']} {r.get('kind', '?')} "
              f"{r['wall_s']:.0f} s{err} (elapsed {el / 60:.1f} min, left ~{eta / 60:.1f} min)",
              file=sys.stderr, flush=True)

    try:
        results = run_all(job_list, jobs, on_done)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    results.sort(key=lambda r: r["seed"])
    wall = time.perf_counter() - t0
    report(results, seeds, jobs, wall, a.verbose)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"seeds": seeds, "jobs": jobs, "wall_s": wall,
                                      "results": results}, indent=1, default=str))
        print(f"per-case results: {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
