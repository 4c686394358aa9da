"""Faults and outside views, with real processes: SIGKILL while recording, SIGTERM/Ctrl-C,
an independent Zenoh client (zenoh-cli) watching a live replay, the router."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest

from pipeline.messages import Event, PlantSample
from services.runtime import registry
from services.runtime.config import load_site_config
from services.storage.mcap_store import iter_messages, manifest_path, verify
from services.transport import keys
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port
from tests.services.export import Export, write_export
from tests.services.fakes import pipeline_off_toml

pytestmark = pytest.mark.zenoh
REPO = Path(__file__).resolve().parents[3]
HRSG = [sys.executable, "-m", "hrsg.cli"]
ZENOH_CLI = Path(sys.executable).with_name("zenoh")


@pytest.fixture(scope="module")
def export_30m(tmp_path_factory: pytest.TempPathFactory) -> Export:
    # Half an hour outlasts every paced run here (the slowest, 20x, plays it in 90 s; the
    # tests stop theirs after a few seconds) and keeps each run's model identification short.
    return write_export(tmp_path_factory.mktemp("exp") / "unit1.csv", hours=0.5, seed=5)


def _spawn(args: list[str], **kw: object) -> subprocess.Popen[str]:
    return subprocess.Popen([*HRSG, "-q", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)  # type: ignore[call-overload]


def _observer(port: int) -> tuple[ZenohBus, object]:
    bus = ZenohBus.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=()))
    return bus, bus.subscribe(keys.sample(), capacity=100_000)


def _last_seq_seen(sub: object, until_s: float) -> int:
    last = -1
    deadline = time.monotonic() + until_s
    while time.monotonic() < deadline:
        r = sub.recv(0.05)  # type: ignore[attr-defined]
        while r is not None:
            last = msgspec.json.decode(r.payload, type=PlantSample).seq
            r = sub.try_recv()  # type: ignore[attr-defined]
    return last


def _wait_for_line(path: Path, text: str, proc: subprocess.Popen[str], timeout_s: float
                   ) -> None:
    """Until a line of ``path`` contains ``text`` (the process still running)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(text in line for line in path.read_text().splitlines()):
            return
        assert proc.poll() is None, f"exited ({proc.returncode}) before printing {text!r}"
        time.sleep(0.05)
    raise AssertionError(f"no line with {text!r} within {timeout_s} s: "
                         f"{path.read_text()[-1000:]}")


def test_sigkill_loses_at_most_about_2_s(export_30m: Export, tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    port = free_tcp_port()
    speed = 20.0  # ticks (plant seconds) per wall second
    bus, sub = _observer(port)
    p = _spawn(["replay", str(export_30m.csv), "--speed", str(speed), "--record", str(out),
                "--listen", f"tcp/127.0.0.1:{port}", "--services", "replay,recorder"])
    try:
        # wait for the stream, let it run 3 s, then kill it without warning
        first = -1
        t_end = time.monotonic() + 60
        while first < 0 and time.monotonic() < t_end:
            first = _last_seq_seen(sub, 0.2)
        assert first >= 0, "no samples seen from the replay"
        last_seen = _last_seq_seen(sub, 3.0)
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
        bus.close()
    assert not manifest_path(out).exists()
    seqs = [msgspec.json.decode(m.payload, type=PlantSample).seq
            for m in iter_messages(out, [keys.sample()], partial_ok=True)]
    assert seqs == list(range(len(seqs))), "the partial file is a prefix of the stream"
    lost_s = (last_seen - (seqs[-1] if seqs else -1)) / speed
    assert lost_s <= 2.0, f"lost {lost_s:.2f} s of recording"
    assert not verify(out).ok  # not finished: verify says so


@pytest.mark.parametrize("layout,sig", [("threads", signal.SIGTERM),
                                        ("processes", signal.SIGINT)])
def test_stop_signal_finishes_the_recording(export_30m: Export, tmp_path: Path, layout: str,
                                            sig: int) -> None:
    out = tmp_path / "stopped.mcap"
    port = free_tcp_port()
    bus, sub = _observer(port)
    extra = ["--processes"] if layout == "processes" else []
    p = _spawn(["replay", str(export_30m.csv), "--speed", "50", "--record", str(out),
                "--listen", f"tcp/127.0.0.1:{port}", "--fit-hours", "0.1", *extra])
    try:
        seen = -1
        t_end = time.monotonic() + 60
        while seen < 20 and time.monotonic() < t_end:
            seen = max(seen, _last_seq_seen(sub, 0.2))
        assert seen >= 20
        p.send_signal(sig)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
        bus.close()
    assert p.returncode == 130, err
    rep = verify(out)
    assert rep.ok, rep.problems
    ev = [msgspec.json.decode(m.payload, type=Event) for m in iter_messages(out, [keys.event()])]
    end = next(e for e in ev if e.kind == "replay.end")
    assert end.data["interrupted"] is True
    n = sum(1 for _ in iter_messages(out, [keys.sample()]))
    assert n == end.data["ticks"] >= seen + 1  # everything published was recorded


def readme_zenoh_example() -> list[str]:
    """The zenoh-cli command of the README's "Watching from outside", as argv."""
    import re
    import shlex

    text = (Path(__file__).resolve().parents[3] / "README.md").read_text()
    m = re.search(r"`(zenoh --connect [^`]+ subscribe [^`]+)`", text)
    assert m, "the README's zenoh-cli example is gone"
    return shlex.split(m.group(1))


def test_independent_zenoh_client_sees_live_samples(export_30m: Export, tmp_path: Path) -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    # The replay starts paused, so the outside client can join before the first tick.
    rp = _spawn(["replay", str(export_30m.csv), "--speed", "200", "--end", "+5m", "--paused",
                 "--listen", ep, "--services", "replay"])
    out_file = tmp_path / "zenoh-cli.txt"
    cli = None
    ctl = ZenohBus.open(ZenohOptions(connect=(ep,), listen=()))
    try:
        status: list[object] = []
        t_end = time.monotonic() + 60
        while not status and time.monotonic() < t_end:
            status = ctl.get(keys.replay_control(), payload=b'{"op": "status"}', timeout_s=0.5)
        assert status, "replay control queryable never answered"
        # The README's own example line, on this test's endpoint, isolated from other
        # sessions (no scouting, no listening) and printing keys beside the values.
        args = readme_zenoh_example()
        args[args.index("--connect") + 1] = ep
        cli = subprocess.Popen(  # output to a file: a full pipe would stall its callbacks
            [str(ZENOH_CLI), "--cfg", "scouting/multicast/enabled:false",
             "--cfg", "listen/endpoints:[]", *args[1:], "--line", "{key} {value}"],
            stdout=out_file.open("w"), stderr=subprocess.DEVNULL, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})  # each line as it is printed
        # The client's subscriber is in place once the paused replay's heartbeats (every
        # second, on hrsg/u1/health/*) reach it; only then is the first tick published.
        _wait_for_line(out_file, keys.prefix() + "/health/", cli, 60.0)
        replies = ctl.get(keys.replay_control(), payload=b'{"op": "resume"}')
        assert len(replies) == 1 and replies[0].ok
        rp.communicate(timeout=60)
        assert rp.returncode == 0
        # The client prints each message from a Python callback, in arrival order: the
        # replay's end event comes after its last sample.
        _wait_for_line(out_file, '"replay.end"', cli, 30.0)
    finally:
        ctl.close()
        if rp.poll() is None:
            rp.kill()
        if cli is not None:
            cli.send_signal(signal.SIGINT)
            try:
                cli.wait(timeout=10)
            except subprocess.TimeoutExpired:
                cli.kill()
                cli.wait()
    stdout = out_file.read_text()
    samples = [line.split(" ", 1)[1] for line in stdout.splitlines()
               if line.startswith(keys.sample() + " ")]
    bad = [s for s in samples if not s.endswith('"source":"replay"}')]
    assert not bad, bad[:2]
    seqs = [msgspec.json.decode(s, type=PlantSample).seq for s in samples]
    assert seqs == list(range(301)), stdout[-1000:]
    events = [line for line in stdout.splitlines() if line.startswith(keys.event() + " ")]
    assert any('"replay.end"' in e for e in events)


@pytest.mark.parametrize("where", ["listen", "config_file"])
def test_serve_router_routes_between_clients(tmp_path: Path, where: str) -> None:
    """`hrsg serve router --listen EP`, or `--zenoh-config F` whose listen endpoints stand
    as written (not replaced by the default port)."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    if where == "listen":
        router = _spawn(["serve", "router", "--listen", ep])
    else:
        conf = tmp_path / "router.json5"
        conf.write_text('{mode: "router", listen: {endpoints: ["' + ep + '"]}, '
                        'scouting: {multicast: {enabled: false}}}')
        router = _spawn(["serve", "router", "--zenoh-config", str(conf)])
    try:
        assert router.stderr is not None
        line = router.stderr.readline()
        assert f"listening on {ep};" in line, line
        a = ZenohBus.open(ZenohOptions(mode="client", connect=(ep,)))
        b = ZenohBus.open(ZenohOptions(mode="client", connect=(ep,)))
        sub = b.subscribe("hrsg/**")
        tok = b.declare_token("hrsg/u1/health/x")
        live = a.subscribe_liveliness("hrsg/u1/health/*")
        assert live.recv(10) is not None
        pub = a.publisher(keys.sample())
        for i in range(100):
            pub.put(b'{"seq": %d}' % i)
        got = [sub.recv(5) for _ in range(100)]
        assert all(g is not None for g in got)
        tok.close()
        a.close()
        b.close()
        router.send_signal(signal.SIGTERM)
        router.wait(10)
        assert router.returncode == 0
    finally:
        if router.poll() is None:
            router.kill()



def test_serve_services_from_a_site_config(export_30m: Export, tmp_path: Path) -> None:
    """`hrsg serve replay` and `hrsg serve recorder` as separate processes from one site
    TOML: each waits for the other (liveliness), the recording is complete. The site runs
    only these two (the pipeline services disabled), so the barrier waits for no one else."""
    port = free_tcp_port()
    out = tmp_path / "site.mcap"
    site = tmp_path / "site.toml"
    site.write_text(f'unit = "u1"\n[replay]\nfile = "{export_30m.csv}"\nafap = true\n'
                    f'end = "+15m"\nprogress = false\n[record]\nout = "{out}"\n'
                    + pipeline_off_toml())
    assert registry.selected(load_site_config(str(site))) == ("recorder", "replay")
    rec = _spawn(["serve", "recorder", "--config", str(site), "--connect",
                  f"tcp/127.0.0.1:{port}"])
    rp = _spawn(["serve", "replay", "--config", str(site), "--listen",
                 f"tcp/127.0.0.1:{port}"])
    try:
        _, rp_err = rp.communicate(timeout=90)
        _, rec_err = rec.communicate(timeout=60)
    finally:
        for p in (rp, rec):
            if p.poll() is None:
                p.kill()
    assert rp.returncode == 0, rp_err
    assert rec.returncode == 0, rec_err
    assert verify(out).ok
    seqs = [msgspec.json.decode(m.payload, type=PlantSample).seq
            for m in iter_messages(out, [keys.sample()])]
    assert seqs == list(range(901))
