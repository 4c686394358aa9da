"""The pipeline at any sampling period, on exports we did not shape for it (issue 14).

The bundled demo scenario (``leak-persistent``, seed 3, 2 h: a 0.49 kg/s leak through a
shut valve from the start, then a +25 MW GT ramp at 6 MW/min) exported as a plant's
historian would:

* sampled every 1, 5, 10, 30 and 60 s (``hrsg simulate --period S``; the tag map written
  with it gives that period);
* archived by exception with heartbeats of 60, 600 and 3,600 s (``--archive exception
  --heartbeat H``): a steady setpoint appears once per heartbeat. Twice: with a tag map
  that leaves ``max_gap_s`` to the defaults (30 s for analog signals, 8 h for step ones),
  and with the tag map after ``hrsg inspect``'s advice is applied (every "add max_gap_s =
  X under [signals.Y]" of its warnings).

Each case runs through the default ``hrsg replay`` path (``services.runtime.pipeline_run
.run_replay``: identification from the file, every service): in shadow mode, and in
closed loop on the twin with the proposed and the baseline controller. Per case: ticks,
the share of ticks each service was frozen or held (and why), the delay from the first
tick to the confirmed leak alarm, and the twin's RMSE, RMSE* (where spray can act: not
while the valve is shut with the steam below setpoint, the undershoot a leak causes that
no spray controller can remove; as benchmarks/control_eval.py) and peak overshoot, proposed
against baseline.

Goals: no service frozen on more than 1 % of ticks in any case with the defaults; the leak
confirmed within 120 s + 2 periods; at 30 s the proposed controller's RMSE* at least 50 %
below the baseline's.

    .venv/bin/python benchmarks/periods.py [--cases 1,5,30,exc600] [--no-twin] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import runs  # noqa: E402
from pipeline.historian import inspect_file, load_tagmap  # noqa: E402
from pipeline.scenarios import simulate_scenario  # noqa: E402
from pipeline.scenarios.export import Archive, write_export  # noqa: E402
from services.runtime.config import RunConfig  # noqa: E402
from services.runtime.pipeline_run import run_replay  # noqa: E402
from services.storage.runlog import read_topic  # noqa: E402

SCENARIO, SEED, HOURS = "leak-persistent", 3, 2.0  # = recordings/demo/demo-leak-ramp6.csv
SAMPLED = (1, 5, 10, 30, 60)
HEARTBEATS = (60, 600, 3600)
FROZEN_GOAL = 0.01
RMSE_GOAL_30S = 0.50


@dataclass
class Case:
    name: str
    archive: Archive
    tags: str  # "written" | "defaults" | "advice"
    period_s: float
    out: dict[str, Any] = field(default_factory=dict)


def cases(selected: set[str] | None) -> list[Case]:
    out = [Case(f"sampled {p} s", Archive("sampled", float(p)) if p > 1 else
                Archive("sampled", 0.0), "written", float(p)) for p in SAMPLED]
    for hb in HEARTBEATS:
        for tags in ("defaults", "advice"):
            out.append(Case(f"exception {hb} s, {tags}", Archive("exception", 0.0, float(hb)),
                            tags, 1.0))
    if selected:
        keys = {c.name: c for c in out}
        def key(c: Case) -> str:
            n = c.archive.heartbeat_s if c.archive.mode == "exception" else c.period_s
            return f"{c.archive.mode[:3]}{int(n)}" + ("" if c.tags == "written" else
                                                      f"-{c.tags[:3]}")

        short = {key(c): c for c in out}
        out = [c for k, c in {**keys, **short}.items() if k in selected]
    return out


def advised_tagmap(export: Path, tags: Path, out: Path) -> tuple[Path, list[str]]:
    """The tag map with every per-signal max_gap_s fix of inspect's warnings applied."""
    warns = inspect_file(export, load_tagmap(tags)).warnings
    text = tags.read_text()
    applied = []
    for w in warns:
        m = re.search(r"add max_gap_s = (\S+) under \[signals\.(\w+)\]", w)
        if m:
            value, sig = m.group(1), m.group(2)
            text = re.sub(rf"(\[signals\.{sig}\][^\n]*\n)", rf"\1max_gap_s = {value}\n", text)
            applied.append(f"{sig}: max_gap_s = {value}")
    out.write_text(text)
    return out, applied


def leak_delay_s(mcap: Path) -> float | None:
    _, df = read_topic(str(mcap), "leak")
    if df is None or not len(df):
        return None
    t = df["t_ns"].to_numpy(dtype=np.int64)
    conf = np.flatnonzero((df["state"] == "confirmed").to_numpy())
    return None if not len(conf) else (int(t[conf[0]]) - int(t[0])) / 1e9


def twin_kpis(mcap: Path) -> dict[str, float]:
    _, s = read_topic(str(mcap), "sample")
    _, c = read_topic(str(mcap), "command")
    assert s is not None and c is not None
    c = c.set_index("t_ns")
    T = s["values.T_sh_out"].to_numpy(dtype=float)
    sp = s["values.T_sp"].to_numpy(dtype=float)
    u = c.reindex(s["t_ns"])["u_kg_s"].to_numpy(dtype=float)
    e = T - sp
    act = ~((u <= 1e-6) & (e < 0)) & np.isfinite(e)
    return {"rmse_c": float(np.sqrt(np.nanmean(e ** 2))),
            "rmse_act_c": float(np.sqrt(np.mean(e[act] ** 2))),
            "peak_c": float(np.nanmax(e)),
            "travel_kg_s": float(np.nansum(np.abs(np.diff(u))))}


DECLARED: dict[str, tuple[str, ...]] = {"shadow": runs.FULL, "twin": runs.TWIN}


def declared_runs(export: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    tags = Path(f"{export}.tags.toml")
    return {m: replay_config(export, tags, Path("x.mcap"), m) for m in DECLARED}


def replay_config(export: Path, tags: Path, out: Path, mode: str = "shadow",
                  controller: str = "proposed") -> RunConfig:
    return runs.run_config(export, DECLARED[mode], out=out, tags=str(tags), mode=mode,
                           controller=controller)


def replay(export: Path, tags: Path, out: Path, mode: str = "shadow",
           controller: str = "proposed") -> tuple[Any, float]:
    cfg = replay_config(export, tags, out, mode, controller)
    t0 = time.perf_counter()
    summary = run_replay(cfg, quiet=True)
    return summary, time.perf_counter() - t0


def held(summary: Any) -> dict[str, tuple[float, dict[str, int]]]:
    out = {}
    for r in summary.results:
        if isinstance(r.get("ticks"), int) and r.get("held_ticks") is not None and r["ticks"]:
            h = dict(r["held_ticks"])
            out[str(r["name"])] = (sum(h.values()) / r["ticks"], h)
    return out


def run_case(c: Case, result: Any, folder: Path, twin: bool) -> None:
    export = folder / f"{c.name.replace(' ', '_').replace(',', '')}.csv"
    write_export(result, export, "long", archive=c.archive)
    tags = Path(str(export) + ".tags.toml")
    if c.tags in ("defaults", "advice"):
        text = re.sub(r"^max_gap_s = .*\n", "", tags.read_text(), flags=re.M)
        tags = export.with_suffix(".defaults.tags.toml")
        tags.write_text(text)
    if c.tags == "advice":
        tags, c.out["advice"] = advised_tagmap(export, tags,
                                               export.with_suffix(".advice.tags.toml"))
    s, wall = replay(export, tags, folder / f"{export.stem}.shadow.mcap")
    c.out["ticks"] = s.ticks
    c.out["held"] = held(s)
    c.out["leak_delay_s"] = leak_delay_s(folder / f"{export.stem}.shadow.mcap")
    c.out["wall_s"] = wall
    if twin:
        for ctl in ("proposed", "baseline"):
            mc = folder / f"{export.stem}.twin-{ctl}.mcap"
            replay(export, tags, mc, "twin", ctl)
            c.out[ctl] = twin_kpis(mc)


def report(cs: list[Case], twin: bool) -> list[str]:
    lines = []
    svc = ("estimator", "leakage", "gains", "controller")
    head = f"{'case':<28} {'ticks':>6} " + " ".join(f"{s[:10]:>10}" for s in svc) + \
        f" {'leak conf.':>10}"
    if twin:
        head += f" {'RMSE p/b':>12} {'RMSE* p/b':>12} {'lower*':>7} {'peak p/b':>11}"
    lines.append(head)
    fails: list[str] = []
    for c in cs:
        o = c.out
        row = f"{c.name:<28} {o['ticks']:>6} "
        for s in svc:
            frac = o["held"].get(s, (0.0, {}))[0]
            row += f" {100 * frac:>8.1f} %"
            if c.tags != "advice" and frac > FROZEN_GOAL:
                fails.append(f"{c.name}: {s} frozen/held on {100 * frac:.1f} % "
                             f"({o['held'][s][1]})")
        d = o["leak_delay_s"]
        row += f" {d:>8.0f} s" if d is not None else f" {'never':>10}"
        limit = 120 + 2 * c.period_s
        if d is None or d > limit:
            fails.append(f"{c.name}: leak confirmed {'never' if d is None else f'at {d:.0f} s'}"
                         f" (goal {limit:.0f} s)")
        if twin:
            p, b = o["proposed"], o["baseline"]
            red = 1 - p["rmse_act_c"] / b["rmse_act_c"]
            row += (f" {p['rmse_c']:>5.2f}/{b['rmse_c']:<5.2f} {p['rmse_act_c']:>5.2f}/"
                    f"{b['rmse_act_c']:<5.2f} {100 * red:>6.0f}% {p['peak_c']:>5.2f}/"
                    f"{b['peak_c']:<5.2f}")
            if c.name == "sampled 30 s" and red < RMSE_GOAL_30S:
                fails.append(f"{c.name}: RMSE* only {100 * red:.0f} % below the baseline "
                             f"(goal {100 * RMSE_GOAL_30S:.0f} %)")
        lines.append(row)
        if o.get("advice"):
            lines.append(f"{'':<28} advice applied: {'; '.join(o['advice'])}")
    lines.append("")
    lines += [f"FAIL {f}" for f in fails] or ["all goals PASS"]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="", help="comma-separated case names or short keys "
                    "(sam1, sam30, exc600-def, exc600-adv ...); default: all")
    ap.add_argument("--no-twin", action="store_true", help="shadow mode only")
    ap.add_argument("--keep", type=Path, default=None, help="keep the exports and MCAPs here")
    ap.add_argument("--json", type=Path, default=None, help="write the figures as JSON")
    a = ap.parse_args()
    sel = {s.strip() for s in a.cases.split(",") if s.strip()} or None
    cs = cases(sel)
    t0 = time.perf_counter()
    result = simulate_scenario(SCENARIO, hours=HOURS, seed=SEED)
    with tempfile.TemporaryDirectory() as tmp:
        folder = a.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for c in cs:
            run_case(c, result, folder, not a.no_twin)
            print(f"  {c.name}: done ({c.out['wall_s']:.1f} s shadow)", file=sys.stderr,
                  flush=True)
    print(f"benchmarks/periods.py: {SCENARIO} seed {SEED}, {HOURS:g} h, "
          f"{time.perf_counter() - t0:.0f} s")
    for line in report(cs, not a.no_twin):
        print(line)
    if a.json:
        a.json.write_text(json.dumps({c.name: c.out for c in cs}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
