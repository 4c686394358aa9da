"""The fleet report: one self-contained HTML page from the dataset rows (no network, no
script; charts are inline SVG).

Sections: units ranked by leak evidence (water passed while a leak was confirmed, then
periods confirmed, then the largest leak), the control KPI distributions of every run
(box plots over the unit-periods), spray water and minutes above the high-high limit per
unit for the two twins (baseline vs proposed, with the savings), and every task with its
status, its one-line error and links to its own reports. Same rows, same bytes.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pipeline import __version__
from pipeline.fleet.tasks import iso, stamp

LEAK_C = "#d62728"  # leak evidence bars
OFFSET_C = "#ff7f0e"  # meter offset
BASE_C = "#7f7f7f"  # twin baseline
PROP_C = "#1f77b4"  # twin proposed
HEAD_C = "#17324d"  # header bar (as the run report)
DIST_KPIS = (("rmse_c", "RMSE of e [degC]"), ("peak_overshoot_c", "peak overshoot [degC]"),
             ("time_above_hh_s", "time above high-high [s]"),
             ("spray_used_kg", "spray water used [kg]"))
RUN_COLOURS = {"shadow": "#2ca02c", "twin_proposed": PROP_C, "twin_baseline": BASE_C}

CSS = f"""
body {{ font-family: system-ui, sans-serif; margin: 0; color: #222; background: #fff; }}
header {{ background: {HEAD_C}; color: #fff; padding: 14px 24px; }}
header h1 {{ margin: 0; font-size: 22px; }} header .sub {{ opacity: .85; font-size: 13px; }}
main {{ padding: 8px 24px 24px; }} h2 {{ font-size: 17px; border-bottom: 1px solid #ddd; }}
table {{ border-collapse: collapse; font-size: 13px; margin: 6px 0 12px; }}
th, td {{ border: 1px solid #ddd; padding: 3px 8px; text-align: left; }}
th {{ background: #f3f5f7; }} td.n {{ text-align: right; font-variant-numeric: tabular-nums; }}
tr.leak td:first-child {{ border-left: 6px solid {LEAK_C}; }}
tr.offset td:first-child {{ border-left: 6px solid {OFFSET_C}; }}
.bar {{ display: inline-block; height: 11px; background: {LEAK_C}; vertical-align: middle; }}
.bar.off {{ background: {OFFSET_C}; }} .fail {{ color: #b00020; }}
.charts {{ display: flex; flex-wrap: wrap; gap: 18px; }} .hint {{ color: #666; font-size: 12px; }}
footer {{ color: #777; font-size: 12px; padding: 12px 24px; }}
"""


@dataclass(frozen=True)
class UnitRank:
    """One unit's leak evidence over the fleet's periods."""

    unit: str
    periods: int  # periods with a result (ok)
    failed: int  # periods or files that failed
    confirmed: int  # periods in which the detector confirmed a fault
    leak_periods: int  # ... with cause leak
    water_kg: float  # water passed while confirmed with cause leak [kg]
    max_leak_kg_s: float | None  # largest leak estimate while confirmed [kg/s]
    causes: tuple[str, ...]  # causes of the confirmed periods
    first_confirmed_ns: int | None  # earliest confirmed tick [UTC ns]
    meter_offset_kg_s: float | None  # largest meter-offset estimate [kg/s]


def _f(x: Any) -> float | None:
    if x is None or isinstance(x, bool | str):
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def rank_units(rows: Sequence[Mapping[str, Any]]) -> list[UnitRank]:
    """Units ranked by leak evidence: water passed (cause leak), periods with a leak,
    periods confirmed, the largest leak, then by name; units without any result last."""
    by: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by.setdefault(str(r["unit"]), []).append(r)
    out = []
    for unit, rs in by.items():
        ok = [r for r in rs if r.get("status") == "ok"]
        conf = [r for r in ok if r.get("leak_state") == "confirmed"]
        leaks = [r for r in conf if r.get("leak_cause") == "leak"]
        mx = [v for v in (_f(r.get("leak_max_kg_s")) for r in conf) if v is not None]
        mo = [v for v in (_f(r.get("leak_meter_offset_kg_s")) for r in ok) if v is not None]
        firsts = [int(r["leak_first_confirmed"]) for r in conf
                  if r.get("leak_first_confirmed") is not None]
        out.append(UnitRank(
            unit=unit, periods=len(ok), failed=len(rs) - len(ok), confirmed=len(conf),
            leak_periods=len(leaks),
            water_kg=sum(_f(r.get("leak_water_kg")) or 0.0 for r in leaks),
            max_leak_kg_s=max(mx) if mx else None,
            causes=tuple(sorted({str(r.get("leak_cause")) for r in conf})),
            first_confirmed_ns=min(firsts) if firsts else None,
            meter_offset_kg_s=max(mo) if mo else None))
    out.sort(key=lambda u: (u.periods == 0, -u.water_kg, -u.leak_periods, -u.confirmed,
                            -(u.max_leak_kg_s or 0.0), u.unit))  # units with no result last
    return out


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(x: Any, nd: int = 2) -> str:
    v = _f(x)
    return "–" if v is None else f"{v:,.{nd}f}"


def _ranking(ranks: Sequence[UnitRank]) -> str:
    top = max([u.water_kg for u in ranks] + [1e-9])
    head = ("<tr><th>rank</th><th>unit</th><th>leak water passed [kg]</th><th>periods with "
            "a leak</th><th>periods confirmed</th><th>cause(s)</th><th>largest leak "
            "[kg/s]</th><th>first confirmed</th><th>meter offset [kg/s]</th><th>failed</th>"
            "</tr>")
    body = []
    for i, u in enumerate(ranks, 1):
        cls = "leak" if u.leak_periods else ("offset" if "meter_offset" in u.causes else "")
        w = 0 if not u.water_kg else max(2, round(160 * u.water_kg / top))
        bar = f'<span class="bar" style="width:{w}px"></span> ' if w else ""
        if not u.water_kg and u.meter_offset_kg_s:
            bar = '<span class="bar off" style="width:12px"></span> '
        body.append(
            f'<tr class="{cls}"><td class="n">{i}</td><td>{_e(u.unit)}</td>'
            f'<td>{bar}{u.water_kg:,.0f}</td><td class="n">{u.leak_periods} of {u.periods}</td>'
            f'<td class="n">{u.confirmed}</td><td>{_e(", ".join(u.causes) or "none")}</td>'
            f'<td class="n">{_num(u.max_leak_kg_s, 3)}</td>'
            f'<td>{_e(iso(u.first_confirmed_ns)) if u.first_confirmed_ns else "–"}</td>'
            f'<td class="n">{_num(u.meter_offset_kg_s, 3)}</td>'
            f'<td class="n{" fail" if u.failed else ""}">{u.failed}</td></tr>')
    return f"<table>{head}{''.join(body)}</table>"


def _quantiles(v: Sequence[float]) -> tuple[float, float, float, float, float]:
    s = sorted(v)

    def q(p: float) -> float:
        x = p * (len(s) - 1)
        i = math.floor(x)
        j = min(i + 1, len(s) - 1)
        return s[i] + (s[j] - s[i]) * (x - i)

    return s[0], q(0.25), q(0.5), q(0.75), s[-1]


def _boxplot(title: str, groups: Sequence[tuple[str, Sequence[float]]]) -> str:
    """An SVG box plot (min, quartiles, median, max, points) of each group."""
    W, H, L, B = 320, 210, 56, 36
    vals = [x for _, g in groups for x in g]
    if not vals:
        return ""
    lo, hi = min([*vals, 0.0]), max(vals)
    hi = hi if hi > lo else lo + 1.0
    def y(v: float) -> float:
        return 10 + (H - B - 10) * (1 - (v - lo) / (hi - lo))
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
             f'role="img" aria-label="{_e(title)}">',
             f'<text x="{W / 2}" y="{H - 4}" font-size="12" text-anchor="middle">'
             f'{_e(title)}</text>',
             f'<line x1="{L}" y1="10" x2="{L}" y2="{H - B}" stroke="#999"/>']
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        parts.append(f'<text x="{L - 4}" y="{y(v) + 4:.1f}" font-size="10" '
                     f'text-anchor="end">{v:.3g}</text>'
                     f'<line x1="{L}" y1="{y(v):.1f}" x2="{W - 6}" y2="{y(v):.1f}" '
                     'stroke="#eee"/>')
    n = max(len(groups), 1)
    step = (W - L - 10) / n
    for i, (name, g) in enumerate(groups):
        cx = L + step * (i + 0.5)
        col = RUN_COLOURS.get(name, "#9467bd")
        parts.append(f'<text x="{cx:.1f}" y="{H - B + 14}" font-size="10" '
                     f'text-anchor="middle">{_e(name)}</text>')
        if not g:
            continue
        mn, q1, md, q3, mx = _quantiles(g)
        bw = min(44.0, step * 0.6)
        parts.append(
            f'<line x1="{cx:.1f}" y1="{y(mx):.1f}" x2="{cx:.1f}" y2="{y(mn):.1f}" '
            f'stroke="{col}"/>'
            f'<rect x="{cx - bw / 2:.1f}" y="{y(q3):.1f}" width="{bw:.1f}" '
            f'height="{max(y(q1) - y(q3), 1.0):.1f}" fill="{col}" fill-opacity="0.35" '
            f'stroke="{col}"/>'
            f'<line x1="{cx - bw / 2:.1f}" y1="{y(md):.1f}" x2="{cx + bw / 2:.1f}" '
            f'y2="{y(md):.1f}" stroke="{col}" stroke-width="2.5"/>')
        for v in g:
            parts.append(f'<circle cx="{cx + bw / 2 + 6:.1f}" cy="{y(v):.1f}" r="2" '
                         f'fill="{col}"/>')
    parts.append("</svg>")
    return "".join(parts)


def _bars(title: str, units: Sequence[str], series: Sequence[tuple[str, str,
          Sequence[float | None]]], unit_label: str) -> str:
    """Grouped horizontal SVG bars: one row per unit, one bar per series."""
    row_h, L, W = 12 * max(len(series), 1) + 8, 80, 420
    H = 44 + row_h * len(units) + 20
    vals = [v for _, _, s in series for v in s if v is not None]
    top = max([*vals, 1e-9])
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" role="img" '
             f'aria-label="{_e(title)}"><text x="{L}" y="14" font-size="12">{_e(title)} '
             f'[{_e(unit_label)}]</text>']
    for j, (name, col, _) in enumerate(series):
        parts.append(f'<rect x="{L + 80 * j}" y="20" width="10" height="10" '
                     f'fill="{col}"/><text x="{L + 14 + 80 * j}" y="29" '
                     f'font-size="10">{_e(name)}</text>')
    for i, u in enumerate(units):
        y0 = 40 + i * row_h
        parts.append(f'<text x="{L - 6}" y="{y0 + row_h / 2 + 3:.1f}" font-size="11" '
                     f'text-anchor="end">{_e(u)}</text>')
        for j, (_, col, s) in enumerate(series):
            v = s[i]
            if v is None:
                continue
            w = (W - L - 70) * max(v, 0.0) / top
            yy = y0 + 4 + 12 * j
            parts.append(f'<rect x="{L}" y="{yy}" width="{w:.1f}" height="10" fill="{col}"/>'
                         f'<text x="{L + w + 4:.1f}" y="{yy + 9}" font-size="9">'
                         f'{v:,.1f}</text>')
    parts.append("</svg>")
    return "".join(parts)


def _tasks(rows: Sequence[Mapping[str, Any]], links: Mapping[str, Sequence[str]]) -> str:
    head = ("<tr><th>unit</th><th>period start</th><th>status</th><th>leak</th><th>cause"
            "</th><th>RMSE shadow</th><th>spray saved [kg]</th><th>alarm min saved</th>"
            "<th>reports</th><th>error</th></tr>")
    body = []
    for r in rows:
        start = r.get("start")
        folder = None if start is None else f"{r['unit']}/{stamp(int(start))}"
        ls = [] if folder is None else list(links.get(folder, ()))
        a = " ".join(f'<a href="tasks/{_e(folder)}/{_e(n)}">{_e(n.removesuffix(".html"))}'
                     "</a>" for n in ls)
        ok = r.get("status") == "ok"
        body.append(
            f"<tr><td>{_e(r['unit'])}</td><td>{_e(iso(int(start))) if start is not None else '–'}"
            f"</td><td class=\"{'' if ok else 'fail'}\">{_e(r.get('status'))}</td>"
            f"<td>{_e(r.get('leak_state') or '–')}</td><td>{_e(r.get('leak_cause') or '–')}</td>"
            f"<td class=\"n\">{_num(r.get('shadow_rmse_c'))}</td>"
            f"<td class=\"n\">{_num(r.get('savings_spray_kg'), 0)}</td>"
            f"<td class=\"n\">{_num(r.get('savings_alarm_min'), 1)}</td><td>{a}</td>"
            f"<td class=\"fail\">{_e(r.get('error') or '')}</td></tr>")
    return f"<table>{head}{''.join(body)}</table>"


def render_fleet_report(rows: Sequence[Mapping[str, Any]], labels: Sequence[str],
                        links: Mapping[str, Sequence[str]] | None = None,
                        title: str = "HRSG fleet report") -> str:
    """The page (module docstring). ``rows``: the dataset's rows (``start``/``end`` UTC ns);
    ``labels``: the run labels of the fleet; ``links``: task folder (``unit/START``) ->
    report file names in it."""
    links = links or {}
    ranks = rank_units(rows)
    ok = [r for r in rows if r.get("status") == "ok"]
    starts = [int(r["start"]) for r in rows if r.get("start") is not None]
    ends = [int(r["end"]) for r in rows if r.get("end") is not None]
    sub = (f"{len(ranks)} unit(s), {len(rows)} row(s), {len(ok)} ok, "
           f"{len(rows) - len(ok)} failed"
           + (f" · {iso(min(starts))} to {iso(max(ends))}" if starts and ends else "")
           + f" · runs: {', '.join(labels)}")
    charts = []
    for key, name in DIST_KPIS:
        groups = [(lab, [v for v in (_f(r.get(f"{lab}_{key}")) for r in ok) if v is not None])
                  for lab in labels]
        svg = _boxplot(name, groups)
        if svg:
            charts.append(svg)
    units = [u.unit for u in ranks]
    twin = "twin_baseline" in labels and "twin_proposed" in labels
    spray = alarm = ""
    if twin:
        def total(unit: str, col: str, scale: float = 1.0) -> float | None:
            vs = [_f(r.get(col)) for r in ok if r["unit"] == unit]
            vs2 = [v for v in vs if v is not None]
            return sum(vs2) / scale if vs2 else None

        spray = _bars("spray water, twin", units, [
            ("baseline", BASE_C, [total(u, "twin_baseline_spray_used_kg") for u in units]),
            ("proposed", PROP_C, [total(u, "twin_proposed_spray_used_kg") for u in units])],
            "kg")
        alarm = _bars("minutes above the high-high limit, twin", units, [
            ("baseline", BASE_C, [total(u, "twin_baseline_time_above_hh_s", 60.0)
                                  for u in units]),
            ("proposed", PROP_C, [total(u, "twin_proposed_time_above_hh_s", 60.0)
                                  for u in units])], "min")
    parts = [
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(title)}</title><style>{CSS}</style></head><body>",
        f'<header><h1>{_e(title)}</h1><div class="sub">{_e(sub)}</div></header><main>',
        "<section><h2>Units ranked by leak evidence</h2><p class=\"hint\">Leak water: the "
        "detector's leak estimate integrated over the ticks it confirmed a leak (cause "
        "leak). A meter offset (orange) is flow the meter reports that the temperatures "
        f"do not confirm.</p>{_ranking(ranks)}</section>",
        "<section><h2>Control KPI distributions</h2><p class=\"hint\">Box: quartiles and "
        "median over the unit-periods; whiskers: min and max; dots: each period.</p>"
        f"<div class=\"charts\">{''.join(charts) or '<p>no KPIs</p>'}</div></section>",
    ]
    if twin:
        parts.append("<section><h2>Spray water and alarm minutes (what-if, twin)</h2>"
                     f"<div class=\"charts\">{spray}{alarm}</div></section>")
    parts.append(f"<section><h2>Tasks</h2>{_tasks(rows, links)}</section>")
    parts.append(f"</main><footer>Generated by hrsg {_e(__version__)} (pipeline.fleet.report) "
                 "from fleet.parquet. Self-contained: no network needed.</footer></body></html>")
    return "\n".join(parts)
