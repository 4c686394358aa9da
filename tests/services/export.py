"""Cheap historian exports for end-to-end tests: long CSV, exception-reported, with a tag map.

Each signal is a random walk; a row is archived when the value has moved more than the
deadband since the last archived one, or 60 s have passed (like PI's exception reporting
with a maximum interval), plus a few digital-state rows. What the tests compare against is
computed here from the generated rows, independently of the replay.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

T0_NS = 1_714_521_600_000_000_000  # 2024-05-01T00:00:00Z
SIG = {  # signal: (tag, unit, start value, step sd per s, deadband)
    "T_sh_out": ("10HAH50CT001", "degC", 517.0, 0.15, 0.5),
    "T_dsh_out": ("10HAH40CT001", "degC", 420.0, 0.15, 1.0),
    "T_dsh_in": ("10HAH30CT001", "degC", 450.0, 0.1, 0.7),
    "T_spray": ("10LAE50CT001", "degC", 168.0, 0.05, 1.3),
    "m_steam": ("10LBA10CF001", "kg/s", 65.0, 0.05, 0.3),
    "u_cmd": ("10LAE50AA001", "kg/s", 2.0, 0.01, 0.05),
    "m_spray": ("10LAE50CF001", "kg/s", 2.1, 0.01, 0.05),
    "T_gt": ("10MBR10CT001", "degC", 560.0, 0.3, 3.0),
    "P_gt": ("10MKA01CE001", "MW", 180.0, 0.1, 0.8),
    "T_sp": ("10HAH50DT001", "degC", 517.0, 0.0, 0.1),
}


@dataclass
class Export:
    csv: Path
    tags: Path
    rows: int  # data rows written (excluding the header)
    ticks: int  # 1 s ticks from the first to the last timestamp
    first_ns: int
    last_ns: int


def write_export(path: Path, hours: float, seed: int = 0, bad_rows: int = 5) -> Export:
    rng = np.random.default_rng(seed)
    n = int(hours * 3600) + 1
    cols_t, cols_tag, cols_v, cols_s = [], [], [], []
    for tag, _unit, v0, sd, db in SIG.values():
        walk = v0 + np.cumsum(rng.normal(0, 3 * sd, n)) if sd else np.full(n, v0)
        keep = np.zeros(n, dtype=bool)
        last_v, last_t = walk[0], 0
        keep[0] = True
        # exception reporting: deadband, or 60 s since the last archived row
        for j in range(1, n):
            if abs(walk[j] - last_v) > db or j - last_t >= 60:
                keep[j] = True
                last_v, last_t = walk[j], j
        keep[n - 1] = True
        idx = np.flatnonzero(keep)
        cols_t.append(idx)
        cols_tag.append(np.full(len(idx), tag))
        cols_v.append(np.round(walk[idx], 3).astype(str))
        cols_s.append(np.full(len(idx), "Good"))
    t = np.concatenate(cols_t)
    tag_a = np.concatenate(cols_tag)
    v = np.concatenate(cols_v).astype(object)
    st = np.concatenate(cols_s).astype(object)
    # A few digital states: value text, status Bad.
    for k in rng.choice(np.flatnonzero(t > 10), size=bad_rows, replace=False):
        v[k], st[k] = "I/O Timeout", "Bad"
    order = np.lexsort((tag_a, t))
    t, tag_a, v, st = t[order], tag_a[order], v[order], st[order]
    stamps = (np.datetime64("2024-05-01T00:00:00") + t.astype("timedelta64[s]"))
    lines = ["Tag,Timestamp,Value,Status"]
    lines += [f"{a},{str(b).replace('T', ' ')},{c},{d}" for a, b, c, d in
              zip(tag_a, stamps, v, st, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    tags = path.with_name(path.name + ".tags.toml")
    body = ['[source]', 'format = "long"', 'timezone = "UTC"',
            'timestamp_format = "%Y-%m-%d %H:%M:%S"', 'period_s = 1.0', 'max_gap_s = 120.0', '']
    for name, (tag, unit, *_rest) in SIG.items():
        body += [f"[signals.{name}]", f'tag = "{tag}"', f'unit = "{unit}"', ""]
    tags.write_text("\n".join(body))
    return Export(path, tags, len(t), n, T0_NS, T0_NS + (n - 1) * 1_000_000_000)
