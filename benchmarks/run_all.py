"""The whole pipeline's figures in one table (issue 6): speed, latency, bus cost, memory.

1. Real-time factor of the full pipeline (every registered service: online PINN adaptation
   included when the gains service is installed) on a 1 s ``normal-day`` export, with
   recording, as fast as possible: threads in one process, and ``--processes``.
   RTF = plant seconds / wall seconds from the first tick published to the recording
   finished (``services.runtime.pipeline_run.RunSummary``).
2. End-to-end latency at 1x and 10x: an observer on the run's Zenoh session timestamps each
   ``sample`` and the ``command`` of the same ``t_ns`` on arrival (wall clock, one process
   clock): latency = command received - sample received; p50 and p99.
3. Pipeline / loop ratio: ticks per second of the Zenoh pipeline (threads) over ticks per
   second of the same core steps called in one Python loop on the same ticks: the cores
   of the services that ran (estimator, leak detector, online PINN with its Adam steps,
   controller), configured by the services themselves (built, never started), fed the
   samples the run recorded and each other's outputs exactly as the services join them
   (leak detector <- estimate; gains <- the estimate's leak; controller <- gains and the
   estimate's leak). Only the core steps are timed; reading the samples and encoding the
   outputs are not. The loop's outputs are then encoded and checked against the recorded
   ``estimate``, ``leak``, ``gains`` and ``command`` streams, message for message: the
   loop did the services' work, no more, no less.
4. Peak memory: largest resident set of the run (threads: this process; processes: the sum
   over the children, sampled every 0.2 s).
5. The 2 h closed-loop twin: ``hrsg replay recordings/demo/demo-leak-ramp6.csv --mode twin
   --controller proposed --afap --record ...`` as a subprocess, whole command and streaming.

Goals: RTF >= 1000x (24 h of 1 s data in <= 90 s) on the 2-core machine; p99 latency at
1x <= 20 ms; pipeline/loop ratio >= 0.5; twin <= 10 s. The model is resolved once before
the runs (``prepare_run_model``, as ``hrsg replay`` does). Prints figures and which
services ran; asserts nothing. Other benchmarks' headline figures are listed as commands
at the end.

    .venv/bin/python benchmarks/run_all.py            # 24 h input (a few minutes)
    .venv/bin/python benchmarks/run_all.py --hours 2 --latency-s 20 --skip-processes
"""

from __future__ import annotations

import argparse
import hashlib
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import msgspec  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

from benchmarks.replay import make_input  # noqa: E402
from services.runtime import registry  # noqa: E402
from services.runtime.config import RecordOptions, ReplayOptions, RunConfig  # noqa: E402
from services.runtime.pipeline_run import RunSummary, run_replay  # noqa: E402
from services.stages.model import prepare_run_model  # noqa: E402
from services.transport import keys  # noqa: E402
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port  # noqa: E402

TWIN_INPUT = REPO / "recordings" / "demo" / "demo-leak-ramp6.csv"  # 2 h with a leak ramp


class _Head(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int = 0


_head = msgspec.json.Decoder(_Head)


class PeakRss:
    """Largest RSS of this process (or of its children, summed), sampled in a thread."""

    def __init__(self, children: bool) -> None:
        self.children = children
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = psutil.Process()
        while not self._stop.wait(0.2):
            try:
                procs = me.children(recursive=True) if self.children else [me]
                rss = sum(p.memory_info().rss for p in procs)
            except psutil.Error:
                continue
            self.peak = max(self.peak, rss)

    def __enter__(self) -> PeakRss:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()


def run_config(csv: Path) -> RunConfig:
    """The benchmark's run: every registered service on ``csv``, the model resolved once
    (as ``hrsg replay`` does), so threads, processes and the loop share it."""
    cfg = RunConfig(replay=ReplayOptions(file=str(csv), afap=True, progress=False),
                    record=RecordOptions(out=str(REPO / "runs" / "bench" / "bench.mcap")))
    cfg = replace(cfg, services=registry.selected(cfg))  # the model goes to bench.model.toml
    cfg, _, _ = prepare_run_model(cfg)
    return cfg


def full_run(cfg: RunConfig, processes: bool, out_dir: Path) -> tuple[RunSummary, int]:
    cfg = replace(cfg, record=RecordOptions(out=str(out_dir / f"bench-{int(processes)}.mcap")),
                  processes=processes)
    with PeakRss(children=processes) as mem:
        s = run_replay(cfg, quiet=True)
    return s, mem.peak


def twin_command(path: Path, out_dir: Path) -> tuple[float, float | None, str]:
    """``hrsg replay PATH --mode twin --controller proposed --afap --record`` as a
    subprocess: (whole command [s], streaming [s] from its summary line, the line)."""
    cmd = [sys.executable, "-m", "hrsg.cli", "-q", "replay", str(path), "--mode", "twin",
           "--controller", "proposed", "--afap", "--record", str(out_dir / "twin.mcap")]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    first = p.stdout.splitlines()[0] if p.stdout else p.stderr.strip()[-200:]
    m = re.search(r"of plant time in ([\d.]+) s", first)
    return wall, float(m.group(1)) if m and p.returncode == 0 else None, first


def latency(csv: Path, speed: float, seconds: float) -> dict[str, Any]:
    """Observer on the run's session: sample received -> command received, by t_ns."""
    port = free_tcp_port()
    cfg = RunConfig(replay=ReplayOptions(file=str(csv), speed=speed, end=f"+{seconds * speed:g}s",
                                         progress=False),
                    zenoh=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    obs = ZenohBus.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=()))
    s_sub = obs.subscribe(keys.sample(), capacity=100_000)
    c_sub = obs.subscribe(keys.command(), capacity=100_000)
    got_s: dict[int, int] = {}
    got_c: dict[int, int] = {}
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            idle = True
            for sub, into in ((s_sub, got_s), (c_sub, got_c)):
                while (r := sub.try_recv()) is not None:
                    into.setdefault(_head.decode(r.payload).t_ns, time.perf_counter_ns())
                    idle = False
            if idle:
                time.sleep(20e-6)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    try:
        summary = run_replay(cfg, quiet=True)
        time.sleep(0.3)
    finally:
        done.set()
        th.join()
        obs.close()
    lat = np.array([(got_c[t] - got_s[t]) / 1e6 for t in got_s if t in got_c])
    return {"ticks": summary.ticks, "joined": len(lat), "commands": len(got_c),
            "p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
            "p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
            "max_ms": float(lat.max()) if len(lat) else None}


@dataclass
class CoreLoop:
    names: list[str]  # cores stepped, in tick order
    ticks: int
    wall_s: float  # time inside the core steps [s]
    per_core_s: dict[str, float]  # of which per core [s]
    adapt_steps: int  # PINN Adam steps taken
    same: dict[str, bool]  # stream -> loop output identical to the recorded stream
    counts: dict[str, int]  # messages per stream from the loop


def _stream_hash(payloads: Any) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    for p in payloads:
        h.update(len(p).to_bytes(8, "little"))
        h.update(p)
        n += 1
    return h.hexdigest(), n


def core_loop(cfg: RunConfig, recording: Path) -> CoreLoop:
    """The cores of the services that ran, in one loop over the recorded samples.

    The services are built from the run's config (so every option, the prepared model and
    the checkpoint are theirs) but never started; their cores are stepped directly.
    """
    from pipeline import estimator as est
    from pipeline import leakage
    from pipeline.errors import InputError
    from pipeline.messages import PlantSample, encode
    from services.runtime.stream import leak_of
    from services.storage.mcap_store import iter_messages
    from services.transport.bus import InMemoryBus
    from services.transport.clock import WallClock

    bus, clock = InMemoryBus(), WallClock()
    built = {n: registry.build(n, cfg, bus, clock) for n in
             ("estimator", "leakage", "gains", "controller") if n in cfg.services}
    e_svc, l_svc = built.get("estimator"), built.get("leakage")
    g_svc, c_svc = built.get("gains"), built.get("controller")
    es = e_svc.state if e_svc is not None else None  # type: ignore[attr-defined]
    ls = l_svc.state if l_svc is not None else None  # type: ignore[attr-defined]
    l_uses_est = l_svc is not None and bool(l_svc.streams)  # type: ignore[attr-defined]
    proposed = cfg.controller == "proposed"
    out: dict[str, list[bytes]] = {k: [] for k in ("estimate", "leak", "gains", "command")}
    seqs = dict.fromkeys(out, 0)
    hashes = {k: hashlib.sha256() for k in out}
    spent = dict.fromkeys(built, 0.0)
    dec = msgspec.json.Decoder(PlantSample)
    pc = time.perf_counter
    ticks = 0

    def emit(stream: str, msg: Any) -> None:
        b = encode(msg)
        hashes[stream].update(len(b).to_bytes(8, "little"))
        hashes[stream].update(b)
        seqs[stream] += 1

    for m in iter_messages(recording, [keys.sample(cfg.unit)]):
        s = dec.decode(m.payload)
        got: dict[str, Any] = {}
        if e_svc is not None:
            a = pc()
            try:
                es, eo = est.step(e_svc.ecfg, es, s.t_ns, s.values, s.quality)  # type: ignore
                em = eo.message(seqs["estimate"])
            except (InputError, ValueError, ArithmeticError):
                em = None
            spent["estimator"] += pc() - a
            if em is not None:
                got["estimate"] = em
                emit("estimate", em)
        if l_svc is not None:
            e = got.get("estimate") if l_uses_est else None
            a = pc()
            ls, lo = leakage.step(l_svc.lcfg, ls, s.t_ns, s.values, s.quality,  # type: ignore
                                  None if e is None else e.leak_kg_s,
                                  None if e is None else e.var.get("leak_kg_s"))
            lm = lo.message(seqs["leak"])
            spent["leakage"] += pc() - a
            emit("leak", lm)
        if g_svc is not None:
            lk = leak_of(g_svc.leak_source, got)  # type: ignore[attr-defined]
            a = pc()
            gm = g_svc.core.step(s, lk).message(seqs["gains"])  # type: ignore[attr-defined]
            spent["gains"] += pc() - a
            got["gains"] = gm
            emit("gains", gm)
        if c_svc is not None:
            lk = leak_of(c_svc.leak_source, got) if proposed else None  # type: ignore
            a = pc()
            cm = c_svc.core.step(s, got.get("gains"), lk).message(  # type: ignore[attr-defined]
                seqs["command"])
            spent["controller"] += pc() - a
            emit("command", cm)
        ticks += 1
    same: dict[str, bool] = {}
    for stream in out:
        if not seqs[stream]:
            continue
        rec_hash, _ = _stream_hash(x.payload for x in iter_messages(
            recording, [f"hrsg/{cfg.unit}/{stream}"]))
        same[stream] = rec_hash == hashes[stream].hexdigest()
    steps = g_svc.core.state.steps if g_svc is not None else 0  # type: ignore[attr-defined]
    return CoreLoop(list(built), ticks, sum(spent.values()), spent, steps, same,
                    {k: v for k, v in seqs.items() if v})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=24.0, help="input length (default 24 h)")
    ap.add_argument("--latency-s", type=float, default=30.0,
                    help="wall seconds of each latency run (1x and 10x; default 30)")
    ap.add_argument("--skip-processes", action="store_true")
    ap.add_argument("--skip-twin", action="store_true",
                    help="skip the 2 h closed-loop twin command (recordings/demo)")
    args = ap.parse_args()
    csv = make_input(args.hours)
    out_dir = REPO / "runs" / "bench"
    cfg = run_config(csv)
    services = cfg.services
    print(f"input {csv.name}: {args.hours:g} h at 1 s; services: {', '.join(services)}",
          flush=True)
    rows: list[tuple[str, str, str]] = []
    th, th_mem = full_run(cfg, False, out_dir)
    rows.append(("full pipeline, threads: real-time factor", f"{th.realtime_factor:,.0f}x",
                 f"{th.sim_s / 3600:.1f} h in {th.stream_wall_s:.1f} s (goal >= 1000x)"))
    rows.append(("  peak memory (this process)", f"{th_mem / 1e6:,.0f} MB", ""))
    if not args.skip_processes:
        pr, pr_mem = full_run(cfg, True, out_dir)
        rows.append(("full pipeline, --processes: real-time factor",
                     f"{pr.realtime_factor:,.0f}x",
                     f"{pr.stream_wall_s:.1f} s streaming, {pr.wall_s:.1f} s with start-up"))
        rows.append(("  peak memory (all children)", f"{pr_mem / 1e6:,.0f} MB", ""))
    loop = core_loop(cfg, Path(th.files[0]))
    loop_rate = loop.ticks / loop.wall_s
    pipe_rate = th.ticks / th.stream_wall_s
    rows.append(("core steps in one loop", f"{loop_rate:,.0f} ticks/s",
                 f"{', '.join(loop.names) or 'none'} on {loop.ticks:,} ticks, "
                 f"{loop.adapt_steps} PINN Adam steps"))
    rows.append(("  per core", ", ".join(f"{n} {1e6 * t / max(loop.ticks, 1):.0f}"
                                         for n, t in loop.per_core_s.items()) + " us/tick", ""))
    rows.append(("  loop outputs = recorded streams",
                 "yes" if loop.same and all(loop.same.values()) else "NO",
                 ", ".join(f"{k} {'same' if v else 'DIFFER'} ({loop.counts[k]:,})"
                           for k, v in loop.same.items())))
    rows.append(("pipeline / loop ratio", f"{pipe_rate / loop_rate:.2f}",
                 f"{pipe_rate:,.0f} ticks/s over Zenoh with recording (goal >= 0.5)"))
    if not args.skip_twin and TWIN_INPUT.exists():
        wall, stream, line = twin_command(TWIN_INPUT, out_dir)
        rows.append(("2 h closed-loop twin (hrsg replay --mode twin)", f"{wall:.1f} s",
                     f"whole command; streaming {stream if stream is not None else '?'} s "
                     f"(goal <= 10 s){'' if stream is not None else ': ' + line}"))
    if "controller" in services:
        for speed in (1.0, 10.0):
            lat = latency(csv, speed, args.latency_s)
            if lat["p50_ms"] is None:
                rows.append((f"latency at {speed:g}x", "n/a", "no command joined"))
                continue
            rows.append((f"latency sample -> command at {speed:g}x",
                         f"p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms",
                         f"max {lat['max_ms']:.1f} ms over {lat['joined']} ticks"
                         + (" (goal p99 <= 20 ms)" if speed == 1.0 else "")))
    else:
        rows.append(("latency sample -> command", "n/a", "no controller service registered"))
    w = max(len(r[0]) for r in rows)
    v = max(len(r[1]) for r in rows)
    print()
    for a, b, c in rows:
        print(f"{a:<{w}}  {b:>{v}}  {c}")
    print("\nother benchmarks (headline figures; run them on their own):")
    for cmd in ("benchmarks/replay.py", "benchmarks/historian.py", "benchmarks/pinn_step.py",
                "benchmarks/estimator_leak.py", "benchmarks/closed_loop.py",
                "benchmarks/leak_eval.py", "benchmarks/fit.py", "benchmarks/unseen.py"):
        if (REPO / cmd).exists():
            print(f"  .venv/bin/python {cmd}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
