"""The self-contained HTML report of one run, or of runs side by side.

One file, no network: the plotly.js bundle is inlined once in the page head, the figure is
a single plotly figure with linked time axes (zoom one plot, all follow), the tables are
plain HTML. Long series are min/max decimated (:mod:`pipeline.report.decimate`) so the
peaks survive. No clock is read: the same analyses give the same bytes.
"""

from __future__ import annotations

import html
import json
import shlex
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
import plotly.graph_objects as go
from plotly.offline import get_plotlyjs
from plotly.subplots import make_subplots

from pipeline import __version__, kpi
from pipeline.report.analysis import Analysis, Trace, compare
from pipeline.report.decimate import decimate

MAX_POINTS = 2000  # per trace, before the min/max decimation's factor of <= 1.5
MAX_EVENT_ROWS = 300  # rows of the events table (the plot shows up to MAX_EVENT_POINTS)
MAX_EVENT_POINTS = 5000

# Quantity colours (single run) and run colours (comparison).
COLOURS = {
    "T_sh_out": "#1f77b4", "x1_est": "#9467bd", "T_sp": "#2ca02c", "hh": "#d62728",
    "u_adv": "#ff7f0e", "u_cmd": "#1f77b4", "m_spray": "#7f7f7f", "leak_est": "#d62728",
    "leak_truth": "#17becf", "leak_residual": "#8c564b", "leak_statistic": "#1f77b4",
    "leak_threshold": "#d62728", "leak_state": "#d62728", "kp": "#1f77b4", "ki": "#ff7f0e",
    "kff": "#2ca02c", "weight_norm": "#9467bd", "weight_max_abs": "#8c564b", "loss": "#7f7f7f",
}
RUN_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd")
SEVERITY_COLOURS = {"debug": "#9e9e9e", "info": "#1f77b4", "warning": "#ff9800",
                    "alarm": "#d62728", "critical": "#7b1fa2"}
GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Temperature control", ("rmse_c", "mae_c", "peak_temp_c", "peak_overshoot_c",
                             "time_above_hh_s", "hh_excursions", "steady_state_error_c",
                             "steady_state_bias_c", "iae", "settling_time_s", "disturbances")),
    ("Spray and valve", ("spray_used_kg", "valve_travel_kg", "valve_travel_pct",
                         "valve_reversals", "dcs_spray_kg", "measured_spray_kg")),
    ("Leak detection", ("leak_detection_delay_s", "false_alarms", "false_alarms_per_day",
                        "alarms", "alarm_time_s", "leak_magnitude_error_kg_s",
                        "leak_magnitude_bias_kg_s")),
    ("Advisory vs DCS", ("advisory_dcs_mae_kg_s", "advisory_dcs_rms_kg_s",
                         "advisory_dcs_max_abs_kg_s", "advisory_dcs_bias_kg_s",
                         "advisory_dcs_spray_diff_kg")),
)
CARDS = ("rmse_c", "peak_overshoot_c", "time_above_hh_s", "steady_state_error_c",
         "spray_used_kg", "leak_detection_delay_s", "false_alarms")

ROWS = ("temperature", "spray", "leak", "state", "gains", "network", "events")
ROW_TITLES = (
    "SH outlet temperature [degC]", "Spray water [kg/s]", "Leak detector residual [kg/s] "
    "and statistic", "Leak alarm state", "PINN gains", "PINN network", "Events",
)
ROW_HEIGHTS = (0.22, 0.16, 0.14, 0.06, 0.14, 0.12, 0.16)


def fmt(v: Any) -> str:
    """A KPI value for a table: em dash for None, thousands separators, 2-3 figures."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if not np.isfinite(v):
            return "—"
        a = abs(v)
        if a >= 1000:
            return f"{v:,.0f}"
        if a >= 100:
            return f"{v:.1f}"
        if a >= 1 or a == 0:
            return f"{v:.2f}"
        return f"{v:.3g}"
    return str(v)


def _e(s: Any) -> str:
    return html.escape(str(s), quote=True)


# --------------------------------------------------------------------------- figure


def _time_axis(analyses: Sequence[Analysis]) -> tuple[bool, list[int]]:
    """(use clock time, per-run origin in ns). Clock time unless compared runs don't overlap."""
    spans = []
    for a in analyses:
        ts = [tr.t_ns for tr in a.series.values() if len(tr.t_ns)]
        spans.append((min(int(t[0]) for t in ts), max(int(t[-1]) for t in ts)) if ts else None)
    real = [s for s in spans if s is not None]
    overlap = len(real) <= 1 or max(s[0] for s in real) < min(s[1] for s in real)
    origins = [s[0] if s is not None else 0 for s in spans]
    return overlap, origins


def build_figure(analyses: Sequence[Analysis]) -> go.Figure:
    """One figure, rows :data:`ROWS` sharing the time axis; one run or several overlaid."""
    secondary = {"leak", "gains", "network"}
    fig = make_subplots(
        rows=len(ROWS), cols=1, shared_xaxes=True, vertical_spacing=0.025,
        row_heights=list(ROW_HEIGHTS), subplot_titles=ROW_TITLES,
        specs=[[{"secondary_y": r in secondary}] for r in ROWS],
    )
    clock, origins = _time_axis(analyses)
    many = len(analyses) > 1
    seen_rows: set[str] = set()

    def x_of(t_ns: np.ndarray[Any, Any], origin: int) -> np.ndarray[Any, Any]:
        if clock:
            return t_ns.astype(np.float64) / 1e6  # ms since epoch on a date axis
        return (t_ns - origin).astype(np.float64) / 3.6e12  # elapsed hours

    def add(a: Analysis, i: int, key: str, row: str, name: str, *, second: bool = False,
            dash: str | None = None, shape: str = "linear", fill: str | None = None,
            width: float = 1.6) -> None:
        tr: Trace | None = a.series.get(key)
        if tr is None or len(tr.t_ns) == 0:
            return
        t, y = decimate(tr.t_ns, tr.y, MAX_POINTS)
        colour = RUN_COLOURS[i % len(RUN_COLOURS)] if many else COLOURS.get(key, "#333333")
        label = f"{a.label}: {name}" if many else name
        fig.add_trace(
            go.Scatter(
                x=x_of(t, origins[i]), y=y, name=label, mode="lines",
                line={"color": colour, "width": width, "dash": dash, "shape": shape},
                fill=fill, legendgroup=row, legendgrouptitle_text=None,
                connectgaps=False,
            ),
            row=ROWS.index(row) + 1, col=1, secondary_y=second,
        )
        seen_rows.add(row)

    for i, a in enumerate(analyses):
        add(a, i, "T_sh_out", "temperature", "T_sh_out measured", width=2)
        if not many:
            add(a, i, "x1_est", "temperature", "x1 estimate (UKF)", dash="dot")
        add(a, i, "T_sp", "temperature", "setpoint T_sp", dash="dash", shape="hv")
        add(a, i, "u_adv", "spray", "advisory u (controller)", shape="hv", width=2)
        add(a, i, "u_cmd", "spray", "DCS demand u_cmd", shape="hv", dash=None if not many
            else "dot")
        add(a, i, "m_spray", "spray", "measured spray m_spray", dash=None if not many
            else "dashdot")
        add(a, i, "leak_est", "spray", "leak estimate", dash="dash")
        add(a, i, "leak_truth", "spray", "true leak (truth file)", dash="longdash")
        add(a, i, "leak_residual", "leak", "residual m_spray - valve flow")
        add(a, i, "leak_statistic", "leak", "decision statistic", second=True)
        add(a, i, "leak_threshold", "leak", "threshold", second=True, dash="dash", shape="hv")
        if many:
            add(a, i, "leak_state", "state", "alarm state", shape="hv")
        else:
            _add_states(fig, a)
            if "leak_state" in a.series:
                seen_rows.add("state")
        add(a, i, "kp", "gains", "Kp [(kg/s)/degC]")
        add(a, i, "kff", "gains", "Kff [(kg/s)/degC]", dash="dash")
        add(a, i, "ki", "gains", "Ki [(kg/s)/(degC s)]", second=True, dash="dot")
        add(a, i, "weight_norm", "network", "weight norm")
        add(a, i, "weight_max_abs", "network", "max |weight|", dash="dash")
        add(a, i, "loss", "network", "adaptation loss", second=True, dash="dot")
        _add_events(fig, a, i, many, x_of, origins[i])
        if a.events is not None and len(a.events):
            seen_rows.add("events")
        hh = a.kpis.get("hh_c")
        if hh is not None and "temperature" in seen_rows and i == 0:
            fig.add_hline(y=float(hh), line={"color": COLOURS["hh"], "dash": "dash",
                                             "width": 1.5},
                          annotation_text=f"high-high {float(hh):g} degC",
                          annotation_position="top left", row=1, col=1)

    span = [x for a, o in zip(analyses, origins, strict=True) for tr in a.series.values()
            if len(tr.t_ns) for x in (x_of(tr.t_ns[:1], o)[0], x_of(tr.t_ns[-1:], o)[0])]
    for r, row in enumerate(ROWS, start=1):
        if row not in seen_rows:
            # An invisible trace makes plotly draw the empty subplot (axes, grid), so the
            # note lands inside it and the shared time axis keeps the run's span.
            if span:
                fig.add_trace(go.Scatter(x=[min(span), max(span)], y=[0.0, 1.0], mode="markers",
                                         marker={"opacity": 0}, showlegend=False,
                                         hoverinfo="skip"), row=r, col=1)
            ax = "x domain" if r == 1 else f"x{r} domain"
            ay = "y domain" if r == 1 else f"y{_yaxis_number(r)} domain"
            fig.add_annotation(text=f"not in this run: no {_missing_what(row)} recorded",
                               xref=ax, yref=ay, x=0.5, y=0.5, showarrow=False,
                               font={"color": "#888888", "size": 13})
    fig.update_yaxes(row=ROWS.index("state") + 1, col=1, range=[-0.1, 2.3],
                     tickvals=[0, 1, 2], ticktext=["normal", "suspected", "confirmed"])
    fig.update_yaxes(title_text="degC", row=1, col=1)
    fig.update_yaxes(title_text="kg/s", row=2, col=1)
    fig.update_yaxes(title_text="kg/s", row=3, col=1, secondary_y=False)
    fig.update_yaxes(title_text="statistic", row=3, col=1, secondary_y=True,
                     rangemode="tozero", showgrid=False)
    fig.update_yaxes(title_text="Kp, Kff", row=5, col=1, secondary_y=False)
    fig.update_yaxes(title_text="Ki", row=5, col=1, secondary_y=True, rangemode="tozero",
                     showgrid=False)
    fig.update_yaxes(title_text="loss", row=6, col=1, secondary_y=True, rangemode="tozero",
                     showgrid=False)
    fig.update_yaxes(title_text="weights", row=6, col=1, secondary_y=False, rangemode="tozero")
    if not clock:
        fig.update_xaxes(title_text="elapsed time [h]", row=len(ROWS), col=1)
    else:
        fig.update_xaxes(type="date")
    fig.update_layout(
        height=1500, template="plotly_white", margin={"l": 70, "r": 40, "t": 40, "b": 40},
        legend={"orientation": "v", "x": 1.02, "y": 1.0, "font": {"size": 11},
                "groupclick": "toggleitem"},
        hovermode="x unified", font={"family": "Segoe UI, Helvetica, Arial, sans-serif"},
        uirevision="hrsg",
    )
    return fig


def _add_states(fig: go.Figure, a: Analysis) -> None:
    """The alarm state strip: amber blocks while suspected, red while confirmed."""
    tr = a.series.get("leak_state")
    if tr is None or len(tr.t_ns) == 0:
        return
    row = ROWS.index("state") + 1
    for name, level, colour in (("suspected", 1.0, "#ffb300"), ("confirmed", 2.0, "#d62728")):
        y = np.where(np.isnan(tr.y), np.nan, np.where(tr.y == level, level, 0.0))
        t, yd = decimate(tr.t_ns, y, MAX_POINTS)
        fig.add_trace(
            go.Scatter(x=t.astype(np.float64) / 1e6, y=yd, name=f"alarm: {name}",
                       mode="lines", line={"color": colour, "width": 1, "shape": "hv"},
                       fill="tozeroy", legendgroup="state"),
            row=row, col=1,
        )


def _yaxis_number(row: int) -> int:
    """Primary y axis number of ``row`` (rows with a secondary axis take two numbers)."""
    n = 1
    for r, name in enumerate(ROWS, start=1):
        if r == row:
            return n
        n += 2 if name in {"leak", "gains", "network"} else 1
    return n


def _missing_what(row: str) -> str:
    return {
        "temperature": "T_sh_out samples", "spray": "spray demand or flow",
        "leak": "leak stream", "state": "leak stream", "gains": "gains stream",
        "network": "gains stream", "events": "events",
    }[row]


def _add_events(fig: go.Figure, a: Analysis, i: int, many: bool, x_of: Any,
                origin: int) -> None:
    ev = a.events
    if ev is None or len(ev) == 0:
        return
    ev = ev.iloc[:MAX_EVENT_POINTS]
    row = ROWS.index("events") + 1
    for sev, grp in ev.groupby(ev["severity"].astype(str), sort=False):
        src = grp["source"].astype(str)
        y = [f"{a.label}: {s}" for s in src] if many else list(src)
        text = [f"{k}: {t}" for k, t in zip(grp["kind"].astype(str), grp["text"].astype(str),
                                            strict=True)]
        fig.add_trace(
            go.Scatter(
                x=x_of(grp["t_ns"].to_numpy(dtype=np.int64), origin), y=y, mode="markers",
                name=f"{a.label}: {sev} events" if many else f"{sev} events",
                marker={"color": SEVERITY_COLOURS.get(str(sev), "#333333"), "size": 9,
                        "symbol": "diamond", "line": {"width": 0.5, "color": "#222"}},
                text=text, hovertemplate="%{y}<br>%{text}<extra></extra>",
                legendgroup="events",
            ),
            row=row, col=1,
        )


# --------------------------------------------------------------------------- page

CSS = """
:root { --ink:#1d2733; --muted:#5f6b7a; --line:#d9dee5; --bg:#f4f6f9; --brand:#17324d;
        --good:#e3f4e6; --bad:#fbe3e1; --warn:#fff4d6; }
* { box-sizing: border-box; }
body { margin:0; font-family:"Segoe UI",Helvetica,Arial,sans-serif; color:var(--ink);
       background:var(--bg); font-size:14px; }
header { background:var(--brand); color:#fff; padding:18px 28px; }
header h1 { margin:0 0 4px 0; font-size:22px; font-weight:600; }
header .sub { color:#c7d3e0; font-size:13px; }
main { padding:18px 28px 40px 28px; max-width:1600px; }
section { background:#fff; border:1px solid var(--line); border-radius:6px;
          padding:14px 18px; margin-bottom:16px; }
h2 { font-size:16px; margin:0 0 10px 0; color:var(--brand); }
h3 { font-size:14px; margin:14px 0 6px 0; color:var(--muted); }
.cards { display:flex; flex-wrap:wrap; gap:12px; }
.card { flex:1 1 150px; border:1px solid var(--line); border-radius:6px; padding:10px 12px;
        background:#fbfcfd; }
.card .k { color:var(--muted); font-size:12px; }
.card .v { font-size:24px; font-weight:600; margin-top:2px; }
.card .u { font-size:12px; color:var(--muted); margin-left:4px; font-weight:400; }
table { border-collapse:collapse; width:100%; }
th, td { border-bottom:1px solid var(--line); padding:5px 8px; text-align:left;
         vertical-align:top; }
th { background:#eef1f5; font-weight:600; font-size:13px; }
td.num { text-align:right; font-variant-numeric:tabular-nums; white-space:nowrap; }
td.def { color:var(--muted); font-size:12px; }
td.better { background:var(--good); font-weight:600; }
td.worse { background:var(--bad); }
tr.group td { background:#f7f8fa; font-weight:600; color:var(--brand); }
.notes { background:var(--warn); border:1px solid #f0d48a; }
.notes li { margin:2px 0; }
.sev-alarm, .sev-critical { color:#b71c1c; font-weight:600; }
.sev-warning { color:#b26a00; }
pre { background:#f7f8fa; border:1px solid var(--line); padding:8px; overflow:auto;
      max-height:320px; font-size:12px; }
.kv td:first-child { color:var(--muted); width:220px; }
.hint { color:var(--muted); font-size:12px; margin:0 0 4px 0; }
footer { color:var(--muted); font-size:12px; padding:0 28px 24px 28px; }
"""


def _cards(a: Analysis) -> str:
    out = []
    for key in CARDS:
        info = kpi.KPI_INFO[key]
        v = a.kpis.get(key)
        out.append(
            f'<div class="card" title="{_e(info.definition)}"><div class="k">{_e(info.label)}'
            f'</div><div class="v">{_e(fmt(v))}<span class="u">{_e(info.unit)}</span></div>'
            "</div>"
        )
    return '<div class="cards">' + "".join(out) + "</div>"


def _kpi_table(a: Analysis) -> str:
    rows = ["<tr><th>KPI</th><th>value</th><th>unit</th><th>definition</th></tr>"]
    for title, keys in GROUPS:
        rows.append(f'<tr class="group"><td colspan="4">{_e(title)}</td></tr>')
        for key in keys:
            info = kpi.KPI_INFO[key]
            rows.append(
                f"<tr><td>{_e(info.label)} <code>{_e(key)}</code></td>"
                f'<td class="num">{_e(fmt(a.kpis.get(key)))}</td><td>{_e(info.unit)}</td>'
                f'<td class="def">{_e(info.definition)}</td></tr>'
            )
    return "<table>" + "".join(rows) + "</table>"


def _compare_table(a: Analysis, b: Analysis) -> str:
    rows = [
        f"<tr><th>KPI</th><th>unit</th><th>{_e(a.label)}</th><th>{_e(b.label)}</th>"
        f"<th>{_e(b.label)} − {_e(a.label)}</th><th>change</th></tr>"
    ]
    by_key = {r.key: r for r in compare(a, b)}
    for title, keys in GROUPS:
        rows.append(f'<tr class="group"><td colspan="6">{_e(title)}</td></tr>')
        for key in keys:
            r, info = by_key[key], kpi.KPI_INFO[key]
            ca = "better" if r.better == "a" else ("worse" if r.better == "b" else "")
            cb = "better" if r.better == "b" else ("worse" if r.better == "a" else "")
            pct = "—" if r.pct is None else f"{r.pct:+.1f} %"
            diff = "—" if r.diff is None else ("+" if r.diff > 0 else "") + fmt(r.diff)
            rows.append(
                f'<tr><td title="{_e(info.definition)}">{_e(info.label)} <code>{_e(key)}'
                f"</code></td><td>{_e(info.unit)}</td>"
                f'<td class="num {ca}">{_e(fmt(r.a))}</td><td class="num {cb}">{_e(fmt(r.b))}'
                f'</td><td class="num">{_e(diff)}</td><td class="num">{_e(pct)}</td></tr>'
            )
    return "<table>" + "".join(rows) + "</table>"


def _notes(analyses: Sequence[Analysis]) -> str:
    items = []
    for a in analyses:
        for n in a.notes:
            pre = f"{a.label}: " if len(analyses) > 1 else ""
            items.append(f"<li>{_e(pre + n)}</li>")
    if not items:
        return ""
    return ('<section class="notes"><h2>Notes: what this run lacks or what was assumed</h2>'
            f"<ul>{''.join(items)}</ul></section>")


def _events_table(a: Analysis) -> str:
    ev = a.events
    if ev is None or len(ev) == 0:
        return "<p>No events recorded.</p>"
    rows = ["<tr><th>time (UTC)</th><th>severity</th><th>source</th><th>kind</th>"
            "<th>text</th></tr>"]
    head = ev.iloc[:MAX_EVENT_ROWS]
    for t_ns, sev, src, kind, text in zip(
        head["t_ns"].tolist(), head["severity"].astype(str).tolist(),
        head["source"].astype(str).tolist(), head["kind"].astype(str).tolist(),
        head["text"].astype(str).tolist(), strict=True,
    ):
        rows.append(
            f"<tr><td>{_e(_clock(int(t_ns), 'ms'))}</td><td class=\"sev-{_e(sev)}\">"
            f"{_e(sev)}</td><td>{_e(src)}</td><td><code>{_e(kind)}</code></td>"
            f"<td>{_e(text)}</td></tr>"
        )
    more = len(ev) - MAX_EVENT_ROWS
    tail = f"<p>… and {more:,} more events (see <code>hrsg export</code>).</p>" if more > 0 else ""
    return "<table>" + "".join(rows) + "</table>" + tail


def _streams_table(a: Analysis) -> str:
    if a.run is None:
        return ""
    rows = ["<tr><th>topic</th><th>schema</th><th>messages</th><th>rejected</th>"
            "<th>first (UTC)</th><th>last (UTC)</th></tr>"]
    for t in a.run.topics:
        first = _clock(t.first_t_ns)
        last = _clock(t.last_t_ns)
        rows.append(
            f"<tr><td><code>{_e(t.topic)}</code></td><td>{_e(t.schema)}</td>"
            f'<td class="num">{t.messages:,}</td><td class="num">{t.rejected:,}</td>'
            f"<td>{_e(first)}</td><td>{_e(last)}</td></tr>"
        )
    return "<table>" + "".join(rows) + "</table>"


def _clock(t_ns: int | None, unit: str = "s") -> str:
    """UTC time of ``t_ns`` as ``YYYY-MM-DD HH:MM:SS[.mmm]``; em dash for None."""
    if t_ns is None:
        return "—"
    ts = pd.Timestamp(int(t_ns), unit="ns", tz="UTC")
    return ts.strftime("%Y-%m-%d %H:%M:%S") + (f".{ts.microsecond // 1000:03d}"
                                                if unit == "ms" else "")


def _metadata(a: Analysis) -> str:
    c = a.context
    kv = [
        ("file", c.get("file")), ("file sha256", c.get("file_sha256")),
        ("recording complete", "yes" if c.get("complete") else "NO (salvaged)"),
        ("unit", c.get("unit")), ("start (UTC)", c.get("start_utc")),
        ("end (UTC)", c.get("end_utc")), ("controller", c.get("controller")),
        ("mode", c.get("mode")), ("spray scored", c.get("command_source")),
        ("setpoint", c.get("setpoint_source")), ("leak truth", c.get("leak_truth")),
        ("high-high limit", f"{c.get('hh_c')} degC"),
        ("load changes (UTC)", ", ".join(c.get("disturbances_utc") or []) or "none"),
    ]
    run = dict(c.get("run") or {})
    cmd = run.get("command_line")
    if cmd:
        try:
            argv = json.loads(cmd)
            if isinstance(argv, list):
                run["command_line"] = shlex.join(str(x) for x in argv)
        except ValueError:
            pass
    long_items = {k: v for k, v in run.items() if len(str(v)) > 120 or "\n" in str(v)}
    kv += [(f"run: {k}", v) for k, v in run.items() if k not in long_items]
    rows = "".join(f"<tr><td>{_e(k)}</td><td>{_e('—' if v is None else v)}</td></tr>"
                   for k, v in kv)
    out = f'<table class="kv">{rows}</table>'
    for k, v in long_items.items():
        out += f"<h3>run: {_e(k)}</h3><pre>{_e(_pretty(v))}</pre>"
    if a.run is not None and a.run.manifest is not None:
        out += f"<h3>audit manifest</h3><pre>{_e(json.dumps(a.run.manifest, indent=2))}</pre>"
    return out


def _pretty(v: Any) -> str:
    s = str(v)
    try:
        return json.dumps(json.loads(s), indent=2)
    except ValueError:
        return s


def render_report(analyses: Sequence[Analysis], title: str | None = None,
                  plotly_js: str | None = None) -> str:
    """The report page (str): one analysis, or two (or more) compared with the first.

    ``plotly_js``: None inlines the plotly.js bundle (self-contained page); else the
    (relative) URL of the bundle written once beside many reports (:func:`plotly_bundle`;
    ``hrsg fleet`` does so: a 4.6 MB bundle per task report would dominate the output)."""
    if not analyses:
        raise ValueError("render_report needs at least one analysis")
    many = len(analyses) > 1
    first = analyses[0]
    run_id = (first.context.get("run") or {}).get("run_id")
    if title is None:
        title = ("HRSG comparison: " + " vs ".join(a.label for a in analyses)) if many else \
            f"HRSG post-event analysis: {first.label}"
    sub = " · ".join(
        f"{a.label}: {a.context.get('start_utc') or '?'} to {a.context.get('end_utc') or '?'}"
        f"{'' if a.context.get('complete', True) else ' (salvaged)'}"
        for a in analyses
    )
    fig = build_figure(analyses)
    plot = fig.to_html(
        full_html=False, include_plotlyjs=False, div_id="hrsg-plots",
        config={"displaylogo": False, "responsive": True,
                "toImageButtonOptions": {"format": "png", "filename": "hrsg-report"}},
    )
    parts = [
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">",
        f"<title>{_e(title)}</title>",
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<style>{CSS}</style>",
        f'<script type="text/javascript">{get_plotlyjs()}</script>' if plotly_js is None
        else f'<script type="text/javascript" src="{_e(plotly_js)}"></script>',
        "</head><body>",
        f"<header><h1>{_e(title)}</h1><div class=\"sub\">{_e(sub)}"
        f"{' · run ' + _e(run_id) if run_id else ''}</div></header><main>",
    ]
    if not many:
        parts.append(f"<section><h2>Key figures</h2>{_cards(first)}</section>")
    parts.append(_notes(analyses))
    if many:
        for b in analyses[1:]:
            parts.append(f"<section><h2>KPIs: {_e(first.label)} vs {_e(b.label)}</h2>"
                         f"{_compare_table(first, b)}</section>")
    parts.append("<section><h2>Time series</h2><p class=\"hint\">Linked time axes: drag to "
                 "zoom any plot, double-click to reset; click a legend entry to hide it."
                 f"</p>{plot}</section>")
    if not many:
        parts.append(f"<section><h2>KPIs</h2>{_kpi_table(first)}</section>")
    for a in analyses:
        head = f": {a.label}" if many else ""
        parts.append(f"<section><h2>Events{_e(head)}</h2>{_events_table(a)}</section>")
    for a in analyses:
        head = f": {a.label}" if many else ""
        parts.append(f"<section><h2>Recorded streams{_e(head)}</h2>{_streams_table(a)}"
                     f"</section><section><h2>Run metadata{_e(head)}</h2>{_metadata(a)}"
                     "</section>")
    parts.append(
        f"</main><footer>Generated by hrsg {_e(__version__)} (pipeline.report) from the MCAP "
        "audit record. KPI definitions: docs/analysis.md. Self-contained: no network needed."
        "</footer></body></html>"
    )
    return "\n".join(p for p in parts if p)


def plotly_bundle() -> str:
    """The plotly.js bundle that :func:`render_report` inlines (for ``plotly_js``)."""
    js: str = get_plotlyjs()
    return js
