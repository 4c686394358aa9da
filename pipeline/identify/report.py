"""The fit report as text (the JSON form is the report dict itself)."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any


def _t(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%SZ")


def _g(v: Any, fmt: str = ".4g") -> str:
    if v is None:
        return "-"
    f = float(v)
    return "-" if not math.isfinite(f) else format(f, fmt)


def report_text(rep: dict[str, Any]) -> str:
    """A plain-text rendering of :func:`pipeline.identify.fit_ticks`' report."""
    out: list[str] = []
    w = rep["window"]
    out.append(f"hrsg fit: {rep.get('source') or '(arrays)'}")
    out.append(
        f"window {_t(w['start_ns'])} .. {_t(w['end_ns'])}, period {rep['period_s']:g} s; "
        f"fitted {w['train_ticks']:,} ticks ({w['train_segments']} stretches) up to "
        f"{_t(w['split_ns'])}, held out {w['test_ticks']:,} ({w['test_segments']})"
    )
    ex = rep["exclusions"]
    parts = ", ".join(f"{k} {v:,}" for k, v in ex["excluded_ticks"].items() if v)
    out.append(
        f"ticks {ex['total_ticks']:,}: used {ex['used_ticks']:,}, excluded "
        + (parts if parts else "none")
    )
    for s, r in ex["by_signal"].items():
        if r:
            out.append(f"  {s}: " + ", ".join(f"{k} {v:,}" for k, v in r.items()))
    for run in ex["stuck_runs"][:10]:
        out.append(f"  stuck {run['signal']} {_t(run['start_ns'])} .. {_t(run['end_ns'])}")
    out.append(f"measured: {', '.join(rep['measured'])}; water from {rep['water_signal']}")
    out.append("")
    out.append(f"{'parameter':<10} {'value':>12} {'95% +/-':>11}  status")
    for n, d in rep["params"].items():
        status = d["status"]
        if status == "held":
            status += f" ({d['reason']})" if d.get("reason") else ""
        out.append(f"{n:<10} {_g(d['value'], '.6g'):>12} {_g(d['ci95'], '.3g'):>11}  {status}")
    for c in rep["correlated"]:
        out.append(f"  confounded: {c['a']} ~ {c['b']} (correlation {c['corr']:+.3f})")
    dv = rep["derived"]
    out.append(
        f"derived at the nominal point: SH time constant {_g(dv['tau_sh_s'], '.1f')} s, "
        f"DSH {_g(dv['tau_dsh_s'], '.1f')} s; spray gain "
        f"{_g(dv['spray_gain_degc_per_kg_s'], '.2f')} degC per kg/s; GT gain "
        f"{_g(dv['gt_gain_degc_per_degc'], '.3f')} degC/degC"
    )
    out.append("")
    ho = rep["held_out"]
    out.append("held-out errors (RMSE, degC)      one-step x1   x2    free-run x1   x2   max|x1|")
    for label, key in (("physics", "physics"), ("physics + NARX", "narx")):
        e = ho.get(key) or {}
        if not e:
            continue
        out.append(
            f"  {label:<30} {_g(e.get('one_step_x1_rmse'), '.3f'):>8} "
            f"{_g(e.get('one_step_x2_rmse'), '.3f'):>6} {_g(e.get('free_run_x1_rmse'), '.3f'):>11} "
            f"{_g(e.get('free_run_x2_rmse'), '.3f'):>6} {_g(e.get('free_run_x1_max'), '.2f'):>7}"
        )
    nx = rep["narx"]
    line = f"NARX: {nx['status']}"
    if nx.get("chosen"):
        ch = nx["chosen"]
        line += (f"; lags x2 {ch['x2_lags']}, water {ch['w_lags']} (ticks), "
                 f"{ch['hidden']} tanh units, trained by {ch.get('training', 'LM')}")
    if nx.get("improvement_free_run_x1") is not None:
        line += f"; free-run x1 error {100 * nx['improvement_free_run_x1']:+.1f} % lower"
    out.append(line)
    for c in nx.get("candidates", []):
        out.append(
            f"  lags x2 {c['x2_lags']} water {c['w_lags']} ({c.get('training', 'eq')}): "
            f"validation free-run x1 {_g(c['validation_free_run_x1_rmse'], '.3f')}, x2 "
            f"{_g(c.get('validation_free_run_x2_rmse'), '.3f')}, score "
            f"{_g(c.get('validation_score'), '.3f')}"
        )
    v = rep["valve"]
    out.append(f"valve: {v['status']}")
    if v.get("demand"):
        pts = ", ".join(f"{a:.3g}:{b:.3g}" for a, b in zip(v["demand"], v["flow"], strict=True))
        out.append(f"  demand:flow (kg/s) {pts}")
    if rep["warnings"]:
        out.append("")
        for wmsg in rep["warnings"]:
            out.append(f"warning: {wmsg}")
    return "\n".join(out) + "\n"
