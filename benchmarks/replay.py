"""Replay + recording benchmark: real-time factor, Zenoh overhead ratio, tick jitter.

1. A 24 h, 1 s historian export (``hrsg simulate --scenario normal-day``: PI-style exception
   reporting, about 1.8 raw rows per tick), made once and cached in runs/bench/.
2. ``hrsg replay --afap --record --services replay,recorder`` on it (record-only: the
   replay and the recorder, no models; the services named, never the default of the day),
   threads in one process (one Zenoh session), and with ``--processes`` (one process per
   service, loopback Zenoh through a router session):
   real-time factor = plant seconds / wall seconds from the first tick published to the
   recording finished (the reader's first pass and process start-up are reported apart).
3. The same messages written straight to MCAP with no Zenoh in between (the replay
   service's publishers write into the same MCAP store, in one thread): the ratio
   direct_wall / zenoh_wall says what the bus costs (1.0 = nothing).
4. ``--speed 1`` for a short run with recording: tick jitter (published - due) p50/p99/max.
5. What ``recv(timeout_s)`` costs (try_recv + adaptive sleeps, 20 us doubling to 1 ms) on a
   sparse stream (one message per 10 ms, two sessions): delivery latency and the CPU time
   of the waiting thread, against Zenoh's blocking ``FifoChannel.recv()`` (no timeout).

Goals (issue 3): >= 20,000x real time with recording; Zenoh overhead ratio >= 0.5; jitter
p99 < 10 ms. Prints figures; asserts nothing.

    .venv/bin/python benchmarks/replay.py                  # everything (about 1-2 minutes)
    .venv/bin/python benchmarks/replay.py --jitter-s 10 --skip-processes
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import msgspec  # noqa: E402

from benchmarks import runs  # noqa: E402
from services.runtime.config import RunConfig  # noqa: E402
from services.runtime.pipeline_run import RunSummary, run_replay  # noqa: E402
from services.stages.replay import ReplayService  # noqa: E402
from services.storage.mcap_store import Recording, RecordingHeader  # noqa: E402
from services.storage.sources import open_source  # noqa: E402
from services.transport.clock import WallClock  # noqa: E402


def make_input(hours: float) -> Path:
    out = REPO / "runs" / "bench" / f"normal-day-{hours:g}h.csv"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        print(f"simulating {hours:g} h export -> {out} ...", flush=True)
        subprocess.run([sys.executable, "-m", "hrsg.cli", "-q", "simulate", "--scenario",
                        "normal-day", "--hours", str(hours), "--out", str(out)], check=True,
                       cwd=REPO)
    return out


class _Stamp(msgspec.Struct, forbid_unknown_fields=False):
    t_ns: int = 0


class _DirectPublisher:
    def __init__(self, bus: _DirectBus, key: str) -> None:
        self.key = key
        self._bus = bus

    def put(self, payload: bytes) -> None:
        self._bus.write(self.key, payload)

    def close(self) -> None:
        pass


class _NullInbox:
    def try_recv(self) -> None:
        return None

    def close(self) -> None:
        pass


class _NullSub:
    def try_recv(self) -> None:
        return None

    def recv(self, timeout_s: float | None = None) -> None:
        return None

    def close(self) -> None:
        pass


class _DirectBus:
    """Publishers that write into MCAP at once, with the recorder's log-time rule."""

    def __init__(self, rec: Recording) -> None:
        self.rec = rec
        self._dec = msgspec.json.Decoder(_Stamp)
        self._last = 0

    def write(self, key: str, payload: bytes) -> None:
        t = self._dec.decode(payload).t_ns or self._last
        self._last = t
        self.rec.write(key, payload, t)

    def publisher(self, key: str) -> _DirectPublisher:
        return _DirectPublisher(self, key)

    def health_publisher(self, key: str, local: bool = True) -> _DirectPublisher:
        return _DirectPublisher(self, key)

    def blocked_put_s(self) -> float:
        return 0.0

    def subscribe(self, key_expr: str, capacity: int = 4096) -> _NullSub:
        return _NullSub()

    def subscribe_liveliness(self, key_expr: str) -> _NullSub:
        return _NullSub()

    def queryable(self, key: str) -> _NullInbox:
        return _NullInbox()

    def get(self, selector: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list:
        return []

    def declare_token(self, key: str) -> _NullInbox:
        return _NullInbox()

    def close(self) -> None:
        pass


DECLARED: dict[str, tuple[str, ...]] = {
    "direct": runs.REPLAY_ONLY,  # the replay service alone, its publishers writing the MCAP
    "record-only": runs.RECORD_ONLY,  # replay and recorder over Zenoh
}


def declared_runs(path: Path) -> dict[str, runs.Run]:
    """Each run of this benchmark as it is built (``tests/test_benchmarks.py``)."""
    return {"direct": direct_config(path), "record-only": pipeline_config(path, Path("x.mcap"),
                                                                          False)}


def direct_config(path: Path) -> RunConfig:
    return replace(runs.run_config(path, DECLARED["direct"]), heartbeat_period_s=1.0)


def direct(path: Path, out: Path) -> dict[str, Any]:
    cfg = direct_config(path)
    t0 = time.monotonic()
    rec = Recording(str(out), RecordingHeader({"run_id": "direct"}))
    bus = _DirectBus(rec)
    svc = ReplayService(cfg, bus, WallClock(), source=open_source(str(path), None, "u1"))  # type: ignore[arg-type]
    svc.start()
    while svc.poll(0.05):
        svc.maybe_heartbeat()
    svc.stop()
    rec.close()
    end = time.monotonic_ns()
    r = svc.result()
    stream_s = (end - r["publish_start_mono_ns"]) / 1e9
    n = sum(s.count for s in rec.totals.values())
    return {"stream_s": stream_s, "wall_s": time.monotonic() - t0, "sim_s": r["sim_s"],
            "messages": n, "ticks": r["ticks"]}


def pipeline_config(path: Path, out: Path, processes: bool, speed: float | None = None,
                    end: str | None = None) -> RunConfig:
    """Replay and recorder over Zenoh (record-only: no models)."""
    return runs.run_config(path, DECLARED["record-only"], out=out, processes=processes,
                           afap=speed is None, speed=speed or 1.0, end=end,
                           command_line=("benchmarks/replay.py",))


def pipeline(path: Path, out: Path, processes: bool, speed: float | None = None,
             end: str | None = None) -> RunSummary:
    return run_replay(pipeline_config(path, out, processes, speed, end), quiet=True)


def recv_cost(seconds: float) -> None:
    import threading

    import numpy as np

    from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = ZenohBus.open(ZenohOptions(listen=(ep,)))
    b = ZenohBus.open(ZenohOptions(connect=(ep,), listen=()))
    try:
        for mode in ("recv(timeout)", "blocking recv()"):
            sub = b.subscribe("bench/lat", capacity=1024)
            time.sleep(0.5)
            pub = a.publisher("bench/lat")
            n = int(seconds / 0.01)
            lat: list[float] = []
            cpu = [0.0]

            def consume(mode: str, n: int, sub: Any, lat: list[float], cpu: list[float]) -> None:
                c0 = time.thread_time()
                raw = sub._sub  # the FifoChannel subscriber, for the blocking variant
                for _ in range(n):
                    if mode == "blocking recv()":
                        payload = raw.recv().payload.to_bytes()
                    else:
                        r = sub.recv(5.0)
                        assert r is not None
                        payload = r.payload
                    lat.append(time.perf_counter() - float(payload))
                cpu[0] = time.thread_time() - c0

            th = threading.Thread(target=consume, args=(mode, n, sub, lat, cpu))
            th.start()
            for _ in range(n):
                pub.put(repr(time.perf_counter()).encode())
                time.sleep(0.01)
            th.join()
            sub.close()
            ms = np.array(lat) * 1e3
            print(f"{mode:<16}: latency p50 {np.percentile(ms, 50):.3f} ms, p99 "
                  f"{np.percentile(ms, 99):.3f} ms; waiting thread CPU "
                  f"{100 * cpu[0] / seconds:.1f} % of one core")
    finally:
        b.close()
        a.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=24.0, help="input length (default 24)")
    ap.add_argument("--input", type=Path, help="use this export instead of simulating one")
    ap.add_argument("--jitter-s", type=float, default=30.0,
                    help="length of the --speed 1 run for jitter [s] (default 30; 0 = skip)")
    ap.add_argument("--skip-processes", action="store_true")
    ap.add_argument("--recv-s", type=float, default=3.0,
                    help="length of the recv(timeout) cost measurement [s] (0 = skip)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each layout (best is shown)")
    args = ap.parse_args()
    path = args.input or make_input(args.hours)
    with tempfile.TemporaryDirectory(prefix="hrsg-bench-") as tmp:
        d = Path(tmp)
        base = min((direct(path, d / f"direct{i}.mcap") for i in range(args.repeat)),
                   key=lambda x: x["stream_s"])
        per_tick = base["messages"] / max(1, base["ticks"])
        print(f"input {path.name}: {base['ticks']:,} ticks, {base['messages']:,} messages "
              f"({per_tick:.2f} per tick: sample + raw rows + events + heartbeats)")
        print(f"direct to MCAP, no Zenoh  : {base['stream_s']:6.2f} s stream "
              f"({base['sim_s'] / base['stream_s']:>9,.0f}x real time), "
              f"{base['messages'] / base['stream_s']:,.0f} msg/s")
        layouts = [False] if args.skip_processes else [False, True]
        for processes in layouts:
            done = [pipeline(path, d / f"p{int(processes)}-{i}.mcap", processes)
                     for i in range(args.repeat)]
            s = min(done, key=lambda x: x.stream_wall_s)
            n = sum(s.topics.values())
            name = ("record-only, --processes" if processes else
                    "record-only, threads    ")
            print(f"{name}   : {s.stream_wall_s:6.2f} s stream "
                  f"({s.realtime_factor:>9,.0f}x real time), {n / s.stream_wall_s:,.0f} msg/s; "
                  f"whole run {s.wall_s:.2f} s ({s.sim_s / s.wall_s:,.0f}x); "
                  f"Zenoh overhead ratio {base['stream_s'] / s.stream_wall_s:.2f}")
        if args.jitter_s > 0:
            s = pipeline(path, d / "paced.mcap", False, speed=1.0, end=f"+{args.jitter_s:g}s")
            print(f"--speed 1, {s.paced_ticks} paced ticks with recording: jitter p50 "
                  f"{s.jitter_p50_ms:.2f} ms, p99 {s.jitter_p99_ms:.2f} ms, "
                  f"max {s.jitter_max_ms:.2f} ms")
    if args.recv_s > 0:
        recv_cost(args.recv_s)
    print("goals: >= 20,000x real time; overhead ratio >= 0.5; jitter p99 < 10 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
