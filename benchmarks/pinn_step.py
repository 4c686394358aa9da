"""Cost per tick of the PINN online step and the controller step (goal: <= 300 us together).

Feeds a simulated high-fidelity run (``training`` scenario) through ``pipeline.pinn.online``
with one torch thread (as the gain service runs it), and times:

* the per-tick path without adaptation (row, residual, features, network, low-pass);
* one adaptation step (window batch, forward, backward, gradient clip, Adam, projection);
* the amortised PINN cost = per-tick + adaptation / adapt_every;
* the controller step (``proposed``, pipeline.control).

Each figure is the best of several repeats (the machine is shared; the minimum is the least
disturbed), in wall-clock and in thread CPU microseconds (CPU time does not count the time
other processes hold the cores, so it is the steadier figure on a loaded machine).

    .venv/bin/python benchmarks/pinn_step.py [--model recordings/models/pinn-small.pt]
        [--adapt-every N] [--ticks 2400]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.control import ControllerConfig, ControllerInputs, PiffGains  # noqa: E402
from pipeline.control import initial_state as ctrl_initial  # noqa: E402
from pipeline.control import step as ctrl_step  # noqa: E402
from pipeline.pinn import checkpoint, online  # noqa: E402
from pipeline.pinn.config import PinnConfig  # noqa: E402
from pipeline.pinn.network import GainNet  # noqa: E402
from pipeline.scenarios import simulate_scenario  # noqa: E402

DEFAULT_MODEL = ROOT / "recordings" / "models" / "pinn-small.pt"


def best_us(fn, repeats: int = 5, number: int = 1) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(wall, CPU) microseconds per call, each the best of ``repeats``."""
    wall = cpu = float("inf")
    for _ in range(repeats):
        t, c = time.perf_counter(), time.thread_time()
        for _ in range(number):
            fn()
        wall = min(wall, (time.perf_counter() - t) / number)
        cpu = min(cpu, (time.thread_time() - c) / number)
    return wall * 1e6, cpu * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--adapt-every", type=int, default=None)
    ap.add_argument("--ticks", type=int, default=2400)
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.model.exists():
        ck = checkpoint.load(a.model)
        cfg, net = ck.config, ck.net
        src = str(a.model)
    else:
        cfg = PinnConfig()
        net = GainNet(cfg)
        src = "untrained network, default config"
    if a.adapt_every is not None:
        cfg = replace(cfg, adapt_every=a.adapt_every)
    sim = simulate_scenario("training", hours=max(a.ticks, cfg.window_ticks + 1600) / 3600.0,
                            seed=1)
    m, tr = sim.measured, sim.truth
    n = sim.n
    ins = [online.PinnInputs(
        t_ns=int(sim.t_ns[k]), T_sh_out_c=float(m["T_sh_out"][k]),
        T_dsh_out_c=float(m["T_dsh_out"][k]), T_gt_c=float(m["T_gt"][k]),
        m_steam_kg_s=float(m["m_steam"][k]), u_kg_s=float(m["u_cmd"][k]),
        leak_kg_s=float(tr["leak_kg_s"][k]), T_sp_c=float(m["T_sp"][k]),
        T_dsh_in_c=float(m["T_dsh_in"][k]), T_spray_c=float(m["T_spray"][k]))
        for k in range(n)]

    # Fill the history (no adaptation), then time the per-tick path on further ticks.
    quiet = replace(cfg, adapt_every=0)
    st = online.initial_state(quiet, net)
    warm = cfg.window_ticks + 10
    for x in ins[:warm]:
        st, _ = online.step(quiet, st, x)
    rest = ins[warm:]
    walls, cpus = [], []
    for r in range(5):
        t, c = time.perf_counter(), time.thread_time()
        for x in rest[r * 300:(r + 1) * 300]:
            st, _ = online.step(quiet, st, x)
        walls.append((time.perf_counter() - t) / 300 * 1e6)
        cpus.append((time.thread_time() - c) / 300 * 1e6)
    tick = (min(walls), min(cpus))

    # One adaptation step on the full window (as the online step runs it).
    st.opt = torch.optim.Adam(st.net.parameters(), lr=cfg.lr, foreach=True)
    adapt = best_us(lambda: online.adapt(cfg, st), repeats=7, number=3)
    values, _, valid = st.hist.window()

    # End-to-end: the real online step with adaptation every N ticks, CPU time.
    st2 = online.initial_state(cfg, GainNet(cfg))
    st2.net.load_state_dict(net.state_dict())
    c0, t0 = time.process_time(), time.perf_counter()
    steps0 = st2.steps
    for x in ins:
        st2, _ = online.step(cfg, st2, x)
    e2e_wall = (time.perf_counter() - t0) / n * 1e6
    e2e_cpu = (time.process_time() - c0) / n * 1e6

    # Controller step (proposed) on the same ticks.
    ccfg = ControllerConfig(controller="proposed")
    cs = ctrl_initial(ccfg)
    cins = [ControllerInputs(t_ns=x.t_ns, T_sh_out_c=x.T_sh_out_c, T_sp_c=x.T_sp_c,
                             T_gt_c=x.T_gt_c, T_dsh_out_c=x.T_dsh_out_c, u_dcs_kg_s=x.u_kg_s,
                             leak_kg_s=x.leak_kg_s, gains=PiffGains(0.45, 0.006, 0.12),
                             mode="active") for x in ins]

    def ctrl_us(c: ControllerConfig) -> tuple[float, float]:
        """Wall and CPU us per controller step with ``c`` (best of 5 runs of 600 ticks)."""
        def run() -> None:
            s = cs
            for x in cins[:600]:
                s, _ = ctrl_step(c, s, x)

        w, cpu = best_us(run, repeats=5)
        return w / 600, cpu / 600

    ctrl = ctrl_us(ccfg)
    # The same with the output characterizer of a steep installed valve (a random plant's
    # quick-opening curve, 25 breakpoints: what the controller service takes from the model).
    from pipeline.scenarios.randomized import valve_curve

    qo = valve_curve("quick-opening", 12.0, 2.5, 0.5, 0.02)
    ctrl_v = ctrl_us(ControllerConfig(controller="proposed", valve_demand=qo.demand,
                                      valve_flow=qo.flow))

    N = cfg.adapt_every
    amort = tuple(tick[i] + (adapt[i] / N if N else 0.0) for i in (0, 1))
    total = tuple(amort[i] + ctrl[i] for i in (0, 1))
    print(f"model: {src}")
    print(f"window {cfg.window_s:g} s ({len(values)} rows, {int(valid.sum())} valid), "
          f"horizon {cfg.horizon_steps} x {cfg.rollout_dt_s:g} s, adapt every {N} ticks, "
          f"torch threads {torch.get_num_threads()}")
    print(f"{'':33s}{'wall us':>10s}{'CPU us':>10s}")

    def line(name: str, v: tuple[float, float], note: str = "") -> None:
        print(f"  {name:31s}{v[0]:10.1f}{v[1]:10.1f}  {note}")

    line("PINN per tick, no adaptation", tick)
    line("PINN adaptation step", adapt, f"(/{N} per tick)")
    line("PINN amortised per tick", amort)  # type: ignore[arg-type]
    line("controller step", ctrl)
    line("controller step, characterizer", ctrl_v,
         f"(ratio {ctrl_v[0] / ctrl[0]:.2f} to the step without, wall)")
    line("total per tick", total,  # type: ignore[arg-type]
         f"goal <= 300 us: wall {'met' if total[0] <= 300 else 'NOT met'} "
         f"(ratio {total[0] / 300:.2f}), CPU {'met' if total[1] <= 300 else 'NOT met'} "
         f"(ratio {total[1] / 300:.2f})")
    print(f"  end-to-end online step over {n} ticks ({st2.steps - steps0} adaptations): "
          f"{e2e_wall:.1f} us wall, {e2e_cpu:.1f} us CPU per tick")
    if a.json:
        import json

        a.json.write_text(json.dumps({
            "total_wall_us": total[0], "total_cpu_us": total[1], "amortised_wall_us": amort[0],
            "controller_wall_us": ctrl[0], "adapt_wall_us": adapt[0], "adapt_every": N}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
