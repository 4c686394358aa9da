"""Recorded runs for the analysis tests, written in the recorder's MCAP layout.

Layout (docs/internals.md, DESIGN section 2): one channel per key, topic = key, schema
name = message type with the committed JSON Schema (encoding ``jsonschema``), message
encoding ``json`` (msgspec encoding of pipeline.messages), ``log_time = t_ns``, a metadata
record ``run``.

Two kinds of run:
- :func:`analytic_run`: signals given by formulas, so KPIs can be derived by hand;
- :func:`closed_loop_run`: the paper's plant model under a PI loop with a GT load ramp and
  a spray-valve leak, with a simple leak detector, so the report has realistic traces.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from mcap.writer import CompressionType, Writer
from scipy.optimize import brentq

import schemas
from pipeline import messages as m
from pipeline.plant.model import Disturbances, PaperParams, rk4_step, steady_state

T0_NS = 1_700_000_000 * 1_000_000_000  # 2023-11-14 22:13:20 UTC
KEY = "hrsg/u1/"


def write_mcap(
    path: Path,
    msgs: Iterable[tuple[str, Any]],
    run_meta: dict[str, str] | None = None,
    chunk_size: int = 64 * 1024,
    finish: bool = True,
) -> Path:
    """Write ``(topic, message)`` pairs (in the order given) as the recorder does."""
    f = path.open("wb")
    w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    w.start(profile="", library="hrsg-tests")
    schema_ids: dict[str, int] = {}
    channel_ids: dict[str, int] = {}
    for topic, msg in msgs:
        if topic not in channel_ids:
            name = type(msg).__name__
            if name not in schema_ids:
                schema_ids[name] = w.register_schema(name, "jsonschema", schemas.load_bytes(name))
            channel_ids[topic] = w.register_channel(topic, "json", schema_ids[name])
        t = int(getattr(msg, "t_ns", 0))
        w.add_message(channel_ids[topic], log_time=t, data=m.encode(msg), publish_time=t,
                      sequence=int(getattr(msg, "seq", 0)))
    if run_meta is not None:
        w.add_metadata("hrsg.run", run_meta)
    if finish:
        w.finish()
    f.close()
    return path


@dataclass
class Run:
    """A synthetic run: its messages and the arrays they were built from."""

    msgs: list[tuple[str, Any]]
    t_s: np.ndarray
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    truth: pd.DataFrame | None = None
    meta: dict[str, str] = field(default_factory=dict)

    def write(self, path: Path, **kw: Any) -> Path:
        return write_mcap(path, self.msgs, self.meta, **kw)


def _sample(k: int, t_ns: int, values: dict[str, float | None]) -> m.PlantSample:
    return m.PlantSample(
        t_ns=t_ns, seq=k, values=values,
        quality={s: ("good" if v is not None else "bad") for s, v in values.items()},
    )


def analytic_run(
    n: int = 3600, period_s: float = 600.0, amp_c: float = 2.0, with_command: bool = True,
    with_leak: bool = True, leak_on_s: int = 1000, alarm_on_s: int = 1100,
    false_alarm: tuple[int, int] = (300, 310),
) -> Run:
    """1 s ticks. T_sh_out = 517 + amp sin(2 pi t / period), T_sp = 517, u_cmd = 2 (DCS),
    advisory u = 2 + sin(2 pi t / period), m_spray = u_cmd + true leak (0.5 kg/s from
    ``leak_on_s``). Leak states: confirmed over ``false_alarm`` and from ``alarm_on_s``,
    normal otherwise; the detector's leak estimate is 0.6 kg/s while confirmed."""
    t = np.arange(n, dtype=np.float64)
    w = 2 * np.pi / period_s
    temp = 517.0 + amp_c * np.sin(w * t)
    u_adv = 2.0 + np.sin(w * t)
    leak = np.where(t >= leak_on_s, 0.5, 0.0)
    confirmed = ((t >= false_alarm[0]) & (t < false_alarm[1])) | (t >= alarm_on_s)
    msgs: list[tuple[str, Any]] = []
    for k in range(n):
        t_ns = T0_NS + k * 1_000_000_000
        vals: dict[str, float | None] = {
            "T_sh_out": float(temp[k]), "T_sp": 517.0, "u_cmd": 2.0,
            "m_spray": 2.0 + float(leak[k]), "P_gt": 150.0, "T_gt": 600.0,
        }
        msgs.append((KEY + "raw", m.RawPoint(t_ns=t_ns, tag="TT1", signal="T_sh_out",
                                             value=float(temp[k]), status="Good", seq=k)))
        msgs.append((KEY + "sample", _sample(k, t_ns, vals)))
        if with_command:
            msgs.append((KEY + "command", m.ControlCommand(
                t_ns=t_ns, seq=k, u_kg_s=float(u_adv[k]), p=0.0, i=float(u_adv[k]), ff=0.0,
                saturated=False, mode="shadow", controller="proposed", dcs_u_kg_s=2.0)))
        if with_leak:
            st = "confirmed" if confirmed[k] else "normal"
            msgs.append((KEY + "leak", m.LeakStatus(
                t_ns=t_ns, seq=k, residual_kg_s=float(leak[k]),
                leak_kg_s=0.6 if confirmed[k] else 0.0, statistic=10.0 if confirmed[k] else 0.0,
                state=st, cause="leak" if confirmed[k] else "none", threshold=5.0)))
    msgs.append((KEY + "event", m.Event(t_ns=T0_NS + alarm_on_s * 10**9, source="leakage",
                                        kind="leak.confirmed", severity="alarm",
                                        text="spray valve leak confirmed")))
    truth = pd.DataFrame({"t_ns": T0_NS + (t * 1e9).astype(np.int64), "leak_kg_s": leak})
    meta = {"run_id": "analytic-1", "command_line": json.dumps(
                ["hrsg", "replay", "analytic.csv", "--record", "run.mcap"]),
            "input_file": "analytic.csv", "input_sha256": "0" * 64,
            "config": json.dumps({"controller": "proposed", "mode": "shadow"})}
    return Run(msgs, t, {"temp": temp, "u_adv": u_adv, "leak": leak, "confirmed": confirmed},
               truth, meta)


def closed_loop_run(
    hours: float = 1.0, controller: str = "proposed", kp: float = 0.8, ki: float = 0.02,
    leak_at_s: float = 2400.0, leak_kg_s: float = 0.6, ramp_at_s: float = 600.0,
    seed: int = 1,
) -> Run:
    """The paper's model, 1 s ticks, PI on T_sh_out (setpoint 517 degC) with a +25 MW GT load
    ramp at 6 MW/min from ``ramp_at_s`` and a leak of ``leak_kg_s`` from ``leak_at_s``. The
    controller acts on the plant (twin mode); a CUSUM on m_spray - u flags the leak."""
    rng = np.random.default_rng(seed)
    p = PaperParams()
    n = int(hours * 3600)
    t = np.arange(n, dtype=np.float64)
    p_gt = 150.0 + np.clip((t - ramp_at_s) * 0.1, 0.0, 25.0)  # 6 MW/min = 0.1 MW/s
    t_gt = 600.0 + 0.8 * (p_gt - 150.0)
    leak = np.where(t >= leak_at_s, leak_kg_s, 0.0)
    d0 = Disturbances(T_gt=600.0, m_steam=65.0, T_spray=150.0)
    # Start in equilibrium at 517 degC: the spray that holds x1 there.
    u0 = float(brentq(lambda u: steady_state(p, u, 0.0, d0)[0] - 517.0, 0.0, 10.0))
    x1, x2 = steady_state(p, u0, 0.0, d0)
    sp = float(x1)  # the loop starts in equilibrium at its setpoint
    integ = u0
    cusum, k_cusum, h_cusum = 0.0, 0.15, 20.0
    state = "normal"
    msgs: list[tuple[str, Any]] = []
    temp = np.empty(n)
    u_arr = np.empty(n)
    for k in range(n):
        t_ns = T0_NS + k * 1_000_000_000
        meas = float(x1 + rng.normal(0.0, 0.15))
        e = meas - sp
        integ = float(np.clip(integ + ki * e, 0.0, 10.0))
        u = float(np.clip(kp * e + integ, 0.0, 10.0))
        m_spray = float(u + leak[k] + rng.normal(0.0, 0.03))
        cusum = max(0.0, cusum + (m_spray - u) - k_cusum)
        new_state = "confirmed" if cusum > h_cusum else ("suspected" if cusum > h_cusum / 4
                                                         else "normal")
        if new_state != state:
            msgs.append((KEY + "event", m.Event(
                t_ns=t_ns, source="leakage", kind=f"leak.{new_state}",
                severity="alarm" if new_state == "confirmed" else "warning",
                text=f"leak detector {state} -> {new_state}")))
            state = new_state
        vals: dict[str, float | None] = {
            "T_sh_out": meas, "T_dsh_out": float(x2), "T_sp": sp, "u_cmd": u, "m_spray": m_spray,
            "P_gt": float(p_gt[k]), "T_gt": float(t_gt[k]), "m_steam": 65.0,
            "T_spray": 150.0, "T_dsh_in": None,
        }
        msgs.append((KEY + "sample", _sample(k, t_ns, vals)))
        msgs.append((KEY + "estimate", m.StateEstimate(
            t_ns=t_ns, seq=k, x1=float(x1), x2=float(x2),
            leak_kg_s=float(min(cusum / 40.0, leak_kg_s)),
            var={"x1": 0.02, "x2": 0.05, "leak_kg_s": 0.01}, nis=1.0)))
        msgs.append((KEY + "leak", m.LeakStatus(
            t_ns=t_ns, seq=k, residual_kg_s=m_spray - u, leak_kg_s=max(0.0, m_spray - u),
            statistic=cusum, state=state,  # type: ignore[arg-type]
            cause="leak" if state != "normal" else "none", threshold=h_cusum)))
        if k % 10 == 0:
            msgs.append((KEY + "gains", m.Gains(
                t_ns=t_ns, seq=k // 10,
                kp=kp * (1 + 0.1 * float(np.tanh((t[k] - ramp_at_s) / 300))),
                ki=ki, kff=0.01, loss=float(abs(e) * 0.01), weight_norm=3.0 + 0.0001 * k,
                weight_max_abs=0.8, adapting=True)))
        msgs.append((KEY + "command", m.ControlCommand(
            t_ns=t_ns, seq=k, u_kg_s=u, p=kp * e, i=integ, ff=0.0,
            saturated=u in (0.0, 10.0), mode="twin", controller=controller,  # type: ignore[arg-type]
            e_c=e, dcs_u_kg_s=u)))
        if k % 60 == 0:
            msgs.append((KEY + "health/estimator", m.Heartbeat(
                service="estimator", status="running", processed=k, dropped=0, t_ns=t_ns)))
        temp[k], u_arr[k] = meas, u
        d = Disturbances(T_gt=float(t_gt[k]), m_steam=65.0, T_spray=150.0)
        x1, x2 = rk4_step(p, x1, x2, u, float(leak[k]), d, 1.0)
    truth = pd.DataFrame({"t_ns": T0_NS + (t * 1e9).astype(np.int64), "leak_kg_s": leak})
    meta = {"run_id": f"loop-{controller}", "command_line": json.dumps(
                ["hrsg", "replay", "twin.csv", "--controller", controller, "--mode", "twin",
                 "--record", "run.mcap"]),
            "input_file": "twin.csv", "input_sha256": "1" * 64,
            "config": json.dumps({"controller": controller, "mode": "twin", "unit": "u1"}),
            "tag_map": "[source]\nformat = \"long\"\n[signals.T_sh_out]\ntag = \"TT1\"\n"}
    return Run(msgs, t, {"temp": temp, "u": u_arr, "leak": leak, "p_gt": p_gt, "sp": sp},
               truth, meta)
