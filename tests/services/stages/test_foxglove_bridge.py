"""The Foxglove bridge's pure parts and its edges, without a client: the time map across
replay passes, the latch store, the allow-list, the typed options (refused with the file,
line and key before anything starts), a busy port (one line, exit 2). The bridge seen by
the npm client against real replays: tests/foxglove."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from hrsg.cli import main
from pipeline.errors import ConfigError, UsageError
from services.runtime.config import RunConfig, load_site_config
from services.runtime.loader import check_run
from services.runtime.registry import selected
from services.stages.foxglove_bridge import (
    FoxgloveBridge,
    FoxgloveOptions,
    LatchStore,
    PassMap,
    allowed,
    parse_listen,
)
from services.transport.bus import InMemoryBus
from services.transport.clock import ManualClock

S = 1_000_000_000


def test_pass_map_gives_file_time_across_shifted_passes() -> None:
    """Pass p starts at published time T_p with shift s_p: a message at published t is at
    file time t - s_p of the last pass with T_p <= t."""
    pm = PassMap()
    assert pm.file_time(123 * S) == 123 * S  # pass 0: no shift
    pm.add(1000 * S, 900 * S)  # a seek back to 100 s at published 1000 s
    pm.add(2000 * S, 1800 * S)
    pm.add(1500 * S, 7 * S)  # out of order: ignored (published time only increases)
    assert pm.file_time(999 * S) == 999 * S
    assert pm.file_time(1000 * S) == 100 * S and pm.file_time(1999 * S) == 1099 * S
    assert pm.file_time(2500 * S) == 700 * S


def test_latch_store_keeps_the_last_of_each_stream_and_each_setup_event() -> None:
    ls = LatchStore(frozenset({"gains"}), frozenset({"model.ready", "replay.start"}))
    ev = "hrsg/u1/event"
    ls.offer("hrsg/u1/gains", "gains", b"g1", 1)
    ls.offer("hrsg/u1/gains", "gains", b"g2", 2)
    ls.offer("hrsg/u1/sample", "sample", b"s", 2)  # not latched
    ls.offer(ev, "event", b"start", 0, ("replay", "replay.start"))
    ls.offer(ev, "event", b"m1", 1, ("estimator", "model.ready"))
    ls.offer(ev, "event", b"m2", 2, ("leakage", "model.ready"))  # another source: kept
    ls.offer(ev, "event", b"m1b", 3, ("estimator", "model.ready"))  # replaces m1
    ls.offer(ev, "event", b"x", 3, ("leakage", "leak.confirmed"))  # not a setup event
    assert ls.for_key("hrsg/u1/gains", ev) == [(b"g2", 2)]
    assert ls.for_key("hrsg/u1/sample", ev) == []
    assert ls.for_key(ev, ev) == [(b"start", 0), (b"m2", 2), (b"m1b", 3)]  # oldest first


def test_allow_list_takes_stream_names_and_key_expressions() -> None:
    assert allowed("hrsg/u1/sample", ())
    assert allowed("hrsg/u1/sample", ("sample",)) and not allowed("hrsg/u1/leak", ("sample",))
    topics = ("gains", "hrsg/u1/health/*")
    assert allowed("hrsg/u1/health/replay", topics) and allowed("hrsg/u1/gains", topics)
    assert not allowed("hrsg/u1/health", topics) and not allowed("hrsg/u2/gains/x", topics)


def test_listen_addresses() -> None:
    assert parse_listen("8765") == ("127.0.0.1", 8765)
    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_listen("[::1]:9000") == ("::1", 9000)
    for bad in ("", "host", "1:2:x", "99999"):
        with pytest.raises(UsageError):
            parse_listen(bad)


def test_options_are_typed_and_a_bad_one_names_file_line_and_key(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = tmp_path / "site.toml"
    head = '[replay]\nfile = "x.csv"\n[services.foxglove]\n'
    cases = {
        'listen = "8765"\nbakclog = 5\n': r"site.toml:5: \[services.foxglove\] bakclog: unknown",
        'listen = "localhost"\n': r"site.toml:4: \[services.foxglove\] listen: 'localhost' is "
                                  r"not \[HOST:\]PORT",
        'port = 8765\nbacklog = 0\n': r"site.toml:5: \[services.foxglove\] backlog: must be >= 1",
        'port = 8765\ntopics = "sample"\n': r"site.toml:5: \[services.foxglove\] topics: "
                                            r"Expected `array`",
    }
    for text, match in cases.items():
        site.write_text(head + text)
        with pytest.raises(ConfigError, match=match):
            check_run(load_site_config(str(site)))
    assert main(["up", "--config", str(site)]) == 2  # before anything starts
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0] and "topics" in err[0], err
    site.write_text(head + 'listen = "0.0.0.0:9001"\ntopics = ["sample", "gains"]\n')
    cfg = load_site_config(str(site))
    check_run(cfg)
    assert "foxglove" in selected(cfg)
    site.write_text(head + 'latched_streams = ["gains"]\n')  # no listen, no port: not wanted
    assert "foxglove" not in selected(load_site_config(str(site)))


def test_replay_foxglove_flag_is_checked(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["replay", "x.csv", "--foxglove", "nohost"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--foxglove" in err[-1] and "[HOST:]PORT" in err[-1]


def test_a_busy_port_is_one_line_with_the_fix() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        cfg = RunConfig(services=("foxglove",), services_cfg={
            "foxglove": {"listen": f"127.0.0.1:{port}", "playback": False}})
        assert FoxgloveOptions.from_run(cfg).address == ("127.0.0.1", port)
        bridge = FoxgloveBridge(cfg, InMemoryBus(), ManualClock())
        with pytest.raises(UsageError) as e:
            bridge.start()
        text = str(e.value)
        assert f"cannot listen on 127.0.0.1:{port}" in text and "--foxglove" in text
        assert "\n" not in text
