"""The benchmark table (issues 6, 20): every figure against a reference of the same run.

``make bench`` runs this with ``--write``: the table is printed and written to
``docs/benchmarks.md`` (its history section kept) and the README's figures (the headline
rows). Every run names its services (``DECLARED``, built by ``declared_runs``; checked by
``tests/test_benchmarks.py``), never the default of the day. Rows, on a 24 h 1 s
``normal-day`` export (made once, cached in runs/bench/):

1. The full pipeline (replay, estimator, leak detector, online PINN gains, controller,
   recorder) as fast as possible, threads in one process and ``--processes``: real-time
   factor = plant seconds / wall seconds from the first tick published to the recording
   finished (``services.runtime.pipeline_run.RunSummary``); peak memory (threads: this
   process; processes: the children summed, sampled every 0.2 s).
2. The same cores alone in one Python loop (the reference for 1): the services are built
   from the run's config, never started, and their cores stepped on the samples the run
   recorded, fed each other's outputs as the services join them; only the core steps are
   timed. The loop's outputs are checked against the recorded streams, message for
   message. Pipeline / loop ratio: ticks/s over Zenoh / ticks/s of the loop.
3. Record-only (``--services replay,recorder``): real-time factor and its ratio to 1; the
   MCAP checked by ``hrsg verify`` and its topics read back with the mcap library.
4. The replay straight to MCAP with no Zenoh in between (the reference for 3: the bus).
5. Latency sample -> command at 1x and 10x: an observer on the run's Zenoh session stamps
   each ``sample`` and the ``command`` of the same ``t_ns`` on arrival; p50, p99, max.
6. The 2 h closed-loop twin (``recordings/demo``) as an ``hrsg replay`` subprocess, the
   whole command; with ``--repo MAIN`` three runs interleaved with that checkout's.
7. The historian reader (``benchmarks/historian.py --hours 24 --multipliers 1,2``) and the
   PINN step (``benchmarks/pinn_step.py``), from their own scripts' ``--json``.

Goals: full pipeline >= 1000x (24 h in <= 90 s); pipeline/loop >= 0.5; record-only >=
20,000x and >= 10x the full pipeline, raw and sample only, verified; p99 latency at 1x <=
20 ms; twin <= 10 s; reader >= 500,000 rows/s; PINN + controller <= 300 us per tick. Prints
figures and whether each goal is met; asserts nothing.

    make bench                                          # the whole table, written
    .venv/bin/python benchmarks/run_all.py --hours 2 --latency-s 5 --skip-processes
    make bench BENCH_ARGS="--repo ../main-checkout"     # with today's main in the same run
"""

from __future__ import annotations

import argparse
import hashlib
import os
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

from benchmarks import runs  # noqa: E402
from benchmarks.replay import make_input  # noqa: E402
from benchmarks.table import Row, commit_of, console, goal, header, write_docs, write_readme  # noqa: E402
from services.runtime import registry  # noqa: E402
from services.runtime.config import RecordOptions, RunConfig  # noqa: E402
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


DECLARED: dict[str, tuple[str, ...]] = {
    "full pipeline": runs.FULL,
    "record-only": runs.RECORD_ONLY,
    "latency": runs.PIPELINE,
    "twin": runs.TWIN,
}


def declared_runs(csv: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    out_dir = REPO / "runs" / "bench"
    return {"full pipeline": full_config(csv),
            "record-only": runs.run_config(csv, DECLARED["record-only"],
                                           out=out_dir / "record-only.mcap"),
            "latency": latency_config(csv, 1.0, 1.0, 7447),
            "twin": twin_argv(TWIN_INPUT, out_dir)}


def full_config(csv: Path) -> RunConfig:
    """The full pipeline with recording on ``csv``."""
    return runs.run_config(csv, DECLARED["full pipeline"],
                           out=REPO / "runs" / "bench" / "bench.mcap")


def run_config(csv: Path) -> RunConfig:
    """The benchmark's run: the full pipeline on ``csv``, the model resolved once (as
    ``hrsg replay`` does), so threads, processes and the loop share it."""
    cfg = full_config(csv)
    cfg = replace(cfg, services=registry.selected(cfg))  # the model goes to bench.model.toml
    cfg, _, _ = prepare_run_model(cfg)
    return cfg


def full_run(cfg: RunConfig, processes: bool, out_dir: Path) -> tuple[RunSummary, int]:
    cfg = replace(cfg, record=RecordOptions(out=str(out_dir / f"bench-{int(processes)}.mcap")),
                  processes=processes)
    with PeakRss(children=processes) as mem:
        s = run_replay(cfg, quiet=True)
    return s, mem.peak


def twin_argv(path: Path, out_dir: Path) -> list[str]:
    return runs.replay_argv(path, DECLARED["twin"], "--mode", "twin", "--controller",
                            "proposed", "--afap", "--record", str(out_dir / "twin.mcap"))


def twin_command(path: Path, out_dir: Path) -> tuple[float, float | None, str]:
    """``hrsg replay PATH --mode twin --controller proposed --afap --record`` as a
    subprocess: (whole command [s], streaming [s] from its summary line, the line)."""
    cmd = twin_argv(path, out_dir)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    first = p.stdout.splitlines()[0] if p.stdout else p.stderr.strip()[-200:]
    m = re.search(r"of plant time in ([\d.]+) s", first)
    return wall, float(m.group(1)) if m and p.returncode == 0 else None, first


def latency_config(csv: Path, speed: float, seconds: float, port: int) -> RunConfig:
    cfg = runs.run_config(csv, DECLARED["latency"], afap=False, speed=speed,
                          end=f"+{seconds * speed:g}s")
    return replace(cfg, zenoh=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))


def latency(csv: Path, speed: float, seconds: float) -> dict[str, Any]:
    """Observer on the run's session: sample received -> command received, by t_ns."""
    port = free_tcp_port()
    cfg = latency_config(csv, speed, seconds, port)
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
            gm = g_svc.core.step(s, lk, got.get("estimate")).message(  # type: ignore[attr-defined]
                seqs["gains"])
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


RECORD_ONLY_RUNS = 3  # the record-only row is the median run of these (5 s each)


def record_only(csv: Path, out_dir: Path) -> tuple[RunSummary, list[float], str, list[str]]:
    """The record-only replay of ``csv``, ``RECORD_ONLY_RUNS`` times: the median run's
    summary, every run's real-time factor, ``hrsg verify``'s line on the median run's MCAP
    and its topics read back with the mcap library (an independent reader). One run of
    5 s moves by a third with the shared machine's load; the median of three less."""
    from mcap.reader import make_reader

    done: list[tuple[RunSummary, Path]] = []
    for i in range(RECORD_ONLY_RUNS):
        out_i = out_dir / f"record-only-{i}.mcap"
        done.append((run_replay(runs.run_config(csv, DECLARED["record-only"], out=out_i),
                                quiet=True), out_i))
    done.sort(key=lambda x: x[0].realtime_factor)
    s, out = done[len(done) // 2]
    rtfs = [x[0].realtime_factor for x in done]
    p = subprocess.run([sys.executable, "-m", "hrsg.cli", "verify", str(out)], cwd=REPO,
                       capture_output=True, text=True, check=False)
    verify = (p.stdout.strip().splitlines() or [p.stderr.strip()])[0]
    if p.returncode != 0:
        verify = f"FAILED ({p.returncode}): {verify}"
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
        topics = sorted({c.topic for c in summary.channels.values()}) if summary else []
    return s, rtfs, verify, topics


def _json_of(cmd: list[str]) -> dict[str, Any] | None:
    """Run a benchmark script that writes ``--json FILE``; its figures (None: it failed)."""
    import json
    import tempfile

    with tempfile.TemporaryDirectory(prefix="hrsg-bench-") as d:
        out = Path(d) / "figures.json"
        p = subprocess.run([sys.executable, *cmd, "--json", str(out)], cwd=REPO,
                           capture_output=True, text=True, check=False)
        if p.returncode != 0 or not out.exists():
            print(f"  {' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()[-300:]}",
                  flush=True)
            return None
        figures: dict[str, Any] = json.loads(out.read_text())
        return figures


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b else "n/a"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=24.0, help="input length (default 24 h)")
    ap.add_argument("--latency-s", type=float, default=30.0,
                    help="wall seconds of each latency run (1x and 10x; default 30)")
    ap.add_argument("--skip-processes", action="store_true")
    ap.add_argument("--skip-twin", action="store_true",
                    help="skip the 2 h closed-loop twin command (recordings/demo)")
    ap.add_argument("--skip-others", action="store_true",
                    help="skip the historian reader and PINN step benchmarks")
    ap.add_argument("--repo", type=Path,
                    help="another checkout (today's main): its twin command and its full "
                    "pipeline command in the same run, for ratios")
    ap.add_argument("--write", action="store_true",
                    help="write docs/benchmarks.md and the README's figures (make bench)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    load0 = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    csv = make_input(args.hours)
    out_dir = REPO / "runs" / "bench"
    cfg = run_config(csv)
    h = f"{args.hours:g} h"
    name = f"runs/bench/{csv.name}"
    print(f"input {csv.name}: {h} at 1 s; full pipeline: {', '.join(cfg.services)}",
          flush=True)
    rows: list[Row] = []

    def add(row: Row) -> None:
        rows.append(row)
        print(f"  {row.what}: {row.figure}  {row.reference}", flush=True)

    full_cmd = (f"hrsg replay {name} --afap --record OUT.mcap --services "
                f"{','.join(DECLARED['full pipeline'])}")
    th, th_mem = full_run(cfg, False, out_dir)
    add(Row(f"full pipeline, {h} of 1 s data, threads", f"{th.realtime_factor:,.0f}x real time",
            f"{th.sim_s / 3600:.1f} h in {th.stream_wall_s:.1f} s of streaming",
            goal(th.realtime_factor >= 1000, ">= 1000x"), full_cmd, headline=True))
    loop = core_loop(cfg, Path(th.files[0]))
    loop_rate = loop.ticks / loop.wall_s
    pipe_rate = th.ticks / th.stream_wall_s
    add(Row("the same cores alone, in one Python loop", f"{loop_rate:,.0f} ticks/s",
            ", ".join(f"{n} {1e6 * t / max(loop.ticks, 1):.0f}"
                      for n, t in loop.per_core_s.items()) + " us/tick; "
            f"{loop.adapt_steps} PINN Adam steps; outputs "
            + ("= the recorded streams" if loop.same and all(loop.same.values()) else
               "DIFFER from the recorded streams: "
               + ", ".join(k for k, v in loop.same.items() if not v)),
            "", "benchmarks/run_all.py (core_loop)"))
    add(Row("pipeline / cores-alone ratio", f"{pipe_rate / loop_rate:.2f}",
            f"{pipe_rate:,.0f} ticks/s over Zenoh with recording / {loop_rate:,.0f} ticks/s",
            goal(pipe_rate / loop_rate >= 0.5, ">= 0.5"), "benchmarks/run_all.py",
            headline=True))
    add(Row("  peak memory, threads (this process)", f"{th_mem / 1e6:,.0f} MB", "", "",
            full_cmd))
    if not args.skip_processes:
        pr, pr_mem = full_run(cfg, True, out_dir)
        add(Row(f"full pipeline, {h}, --processes", f"{pr.realtime_factor:,.0f}x real time",
                f"{pr.stream_wall_s:.1f} s streaming, {pr.wall_s:.1f} s with start-up; "
                f"threads / processes {_ratio(th.realtime_factor, pr.realtime_factor)}",
                goal(pr.realtime_factor >= 1000, ">= 1000x"), full_cmd + " --processes",
                headline=True))
        add(Row("  peak memory, --processes (all children)", f"{pr_mem / 1e6:,.0f} MB", "",
                "", full_cmd + " --processes"))
    ro, ro_all, verify, topics = record_only(csv, out_dir)
    ratio = ro.realtime_factor / th.realtime_factor
    data = [t.rsplit("/", 1)[-1] for t in topics]
    only = {"raw", "sample"} <= set(data) and not set(data) - {"raw", "sample", "event",
                                                               "replay"}
    add(Row(f"record-only replay, {h} (replay, recorder; median of {len(ro_all)})",
            f"{ro.realtime_factor:,.0f}x real time",
            f"runs {', '.join(f'{x:,.0f}x' for x in ro_all)}; "
            f"{ratio:.1f}x the full pipeline's speed; {ro.sim_s / 3600:.1f} h in "
            f"{ro.stream_wall_s:.1f} s; hrsg verify: {verify.split(': ', 1)[-1]}; topics "
            f"{', '.join(topics)}{'' if only else ' (NOT raw and sample only)'}",
            goal(ro.realtime_factor >= 20000 and ratio >= 10 and only
                 and "OK" in verify, ">= 20,000x and >= 10x the full pipeline"),
            f"hrsg replay {name} --afap --record OUT.mcap --services "
            f"{','.join(DECLARED['record-only'])}", headline=True))
    from benchmarks.replay import direct

    d = direct(csv, out_dir / "direct.mcap")
    d_rtf = d["sim_s"] / d["stream_s"]
    add(Row(f"replay straight to MCAP, {h} (no Zenoh)", f"{d_rtf:,.0f}x real time",
            f"record-only over Zenoh / this: {ro.realtime_factor / d_rtf:.2f} (what the bus "
            f"costs; 1.0 = nothing)", "", "benchmarks/replay.py (direct)"))
    if "controller" in cfg.services:
        for speed in (1.0, 10.0):
            lat = latency(csv, speed, args.latency_s)
            if lat["p50_ms"] is None:
                add(Row(f"latency sample -> command at {speed:g}x", "n/a",
                        "no command joined", "", "benchmarks/run_all.py"))
                continue
            add(Row(f"latency sample -> command at {speed:g}x",
                    f"p99 {lat['p99_ms']:.2f} ms", f"p50 {lat['p50_ms']:.2f} ms, max "
                    f"{lat['max_ms']:.1f} ms over {lat['joined']} ticks (an observer on the "
                    "run's session stamps each sample and its command on arrival)",
                    goal(lat["p99_ms"] <= 20, "p99 <= 20 ms") if speed == 1.0 else "",
                    f"hrsg replay {name} --speed {speed:g} --services "
                    f"{','.join(DECLARED['latency'])}",
                    headline=speed == 1.0))
    if not args.skip_twin and TWIN_INPUT.exists():
        twin_rows(args.repo, out_dir, add)
    if not args.skip_others:
        other_rows(add)
    wall = time.perf_counter() - t_start
    print()
    print(console(rows))
    head = header(time.strftime("%Y-%m-%d"), commit_of(REPO), load0, wall,
                  "benchmarks/run_all.py" + "".join(f" {a}" for a in sys.argv[1:]))
    print("\n" + head)
    if args.write:
        write_docs(REPO / "docs" / "benchmarks.md", rows, head, OTHERS)
        write_readme(REPO / "README.md", rows, head)
        print("wrote docs/benchmarks.md and the README's figures")
    return 0


def twin_rows(repo: Path | None, out_dir: Path, add: Any) -> None:
    """The 2 h twin's whole command; with ``repo``, interleaved with that checkout's."""
    import statistics

    cmd = ("hrsg replay recordings/demo/demo-leak-ramp6.csv --mode twin --controller proposed "
           f"--afap --record OUT.mcap --services {','.join(DECLARED['twin'])}")
    ours: list[float] = []
    theirs: list[float] = []
    streams: list[float] = []
    for _ in range(3 if repo is not None else 1):
        wall, stream, line = twin_command(TWIN_INPUT, out_dir)
        if stream is None:
            add(Row("2 h closed-loop twin, whole command", "failed", line, "", cmd))
            return
        ours.append(wall)
        streams.append(stream)
        if repo is not None:
            theirs.append(twin_of(repo, out_dir))
    med = statistics.median(ours)
    ref = f"streaming {statistics.median(streams):.1f} s"
    if theirs:
        ref_med = statistics.median(theirs)
        ref += (f"; {repo.name if repo else ''} (main) in the same runs: median "
                f"{ref_med:.1f} s, main / this {ref_med / med:.2f}")
    add(Row("2 h closed-loop twin, whole command" + (f" (median of {len(ours)})"
                                                      if len(ours) > 1 else ""),
            f"{med:.1f} s", ref, goal(med <= 10, "<= 10 s"), cmd, headline=True))


def twin_of(repo: Path, out_dir: Path) -> float:
    """The twin command run from checkout ``repo`` (its own venv when it has one)."""
    py = repo / ".venv" / "bin" / "python"
    python = str(py) if py.exists() else sys.executable
    argv = runs.replay_argv(TWIN_INPUT, DECLARED["twin"], "--mode", "twin", "--controller",
                            "proposed", "--afap", "--record", str(out_dir / "twin-ref.mcap"),
                            python=python, repo=repo)
    t0 = time.perf_counter()
    p = subprocess.run(argv, cwd=repo, capture_output=True, text=True, check=False)
    if p.returncode != 0:
        raise SystemExit(f"{repo}: {' '.join(argv[2:])} failed: {p.stderr.strip()[-500:]}")
    return time.perf_counter() - t0


def other_rows(add: Any) -> None:
    """The historian reader and the PINN step, from their own scripts (``--json``)."""
    hist = _json_of(["benchmarks/historian.py", "--hours", "24", "--multipliers", "1,2"])
    if hist is not None:
        a, b = hist["runs"][0], hist["runs"][-1]
        add(Row("historian reader, 24 h long export", f"{a['rows_per_s']:,.0f} rows/s",
                f"{a['rows']:,} rows; peak memory {a['peak_mb']:.0f} MB, 48 h "
                f"{b['peak_mb']:.0f} MB (ratio {b['peak_mb'] / a['peak_mb']:.2f}: flat in "
                f"file length)", goal(a["rows_per_s"] >= 500_000, ">= 500,000 rows/s"),
                "benchmarks/historian.py --hours 24 --multipliers 1,2", headline=True))
    pinn = _json_of(["benchmarks/pinn_step.py"])
    if pinn is not None:
        add(Row("PINN online step + controller, per tick", f"{pinn['total_wall_us']:.0f} us",
                f"PINN amortised {pinn['amortised_wall_us']:.0f} us, controller "
                f"{pinn['controller_wall_us']:.0f} us; CPU {pinn['total_cpu_us']:.0f} us",
                goal(pinn["total_wall_us"] <= 300, "<= 300 us"), "benchmarks/pinn_step.py"))


OTHERS: list[tuple[str, str]] = [
    ("benchmarks/twin_wall.py --runs N --repo OTHER",
     "the 2 h closed-loop twin's whole command, this checkout against others, interleaved"),
    ("benchmarks/same_streams.py --repo OTHER",
     "whether two checkouts record the same streams on the demo's three replays"),
    ("benchmarks/tricks.py", "each speed trick of the shell with and without"),
    ("benchmarks/replay.py [--hours H]",
     "replay and recorder: direct to MCAP, record-only threads and --processes, pacing "
     "jitter, receive latency"),
    ("benchmarks/estimator_leak.py", "estimator and leak detector cores, per tick"),
    ("benchmarks/periods.py", "leak detection and control at sampling periods 1 s to 60 s "
     "and exception archives"),
    ("benchmarks/unseen.py --plants N --first-seed 10000",
     "random plants the model was not tuned on: leak detection, offsets, control"),
    ("benchmarks/opcua.py [--units N --seconds S]",
     "the OPC UA source under load: 600 monitored items (50 units), notification -> "
     "sample latency, lost notifications, CPU"),
    ("benchmarks/leak_eval.py, control_eval.py, fit.py, closed_loop.py",
     "detection, control and identification figures on the simulator"),
    ("benchmarks/foxglove_bridge.py [--hours H] [--runs N]",
     "replay and recorder with the Foxglove bridge: no client, a reading client, a stuck "
     "client (needs make foxglove-client)"),
]


if __name__ == "__main__":
    sys.exit(main())
