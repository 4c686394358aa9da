"""Bad OPC UA configuration at start-up: one clear line naming the problem, exit status 2
(``hrsg serve opcua``), never a traceback; the service refuses to start (InputError).

One simulated DCS serves every case: None and Basic256Sha256 SignAndEncrypt endpoints,
user accounts (anonymous refused), a trust list that holds our good client certificate
only, and a String variable beside the Double tags.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from pipeline.errors import InputError
from services.ops.dcs_sim import write_tagmap
from services.stages.opcua import OpcuaSource
from services.transport.bus import InMemoryBus
from services.transport.clock import WallClock
from services.transport.opcua import make_certificate
from services.transport.zenoh_bus import free_tcp_port
from tests.opcua.inproc import SEC, T0, Dcs, Run, source_cfg, table

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def secure_dcs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    d = tmp_path_factory.mktemp("pki")
    scert, skey = make_certificate(d, "dcs", "urn:hrsg:dcs-sim:server", "server", "localhost")
    ccert, ckey = make_certificate(d, "hrsg", "urn:hrsg:client", "client", "localhost")
    bcert, bkey = make_certificate(d / "other", "stranger", "urn:hrsg:client", "client",
                                   "localhost")
    trust = d / "trusted"
    trust.mkdir()
    (trust / "hrsg.der").write_bytes(ccert.read_bytes())
    users = d / "users"
    users.write_text("reader:s3cret\n")
    (d / "pw").write_text("s3cret\n")
    (d / "badpw").write_text("guess\n")
    port = free_tcp_port()
    dcs = Dcs(table(20), port, security=("None", "Basic256Sha256,SignAndEncrypt"),
              certificate=str(scert), private_key=str(skey), trust=str(trust),
              users=str(users))
    dcs.start()
    try:
        yield {"dir": d, "port": port, "cert": ccert, "key": ckey, "bad_cert": bcert,
               "bad_key": bkey, "server_cert": scert, "dcs": dcs}
    finally:
        dcs.close()


def _start(tmp: Path, env: dict[str, Any], signals: dict[str, str] | None = None,
           **source: Any) -> str:
    """Start the source on a tag map with these [source] keys; the InputError's text."""
    p = tmp / "t.tags.toml"
    write_tagmap(f"opc.tcp://127.0.0.1:{env['port']}/", p, **source)
    if signals:
        text = p.read_text()
        for old, new in signals.items():
            text = text.replace(old, new)
        p.write_text(text)
    svc = OpcuaSource(source_cfg(p), InMemoryBus(), WallClock())
    with pytest.raises(InputError) as ei:
        try:
            svc.start()
        finally:
            svc.stop()
    return str(ei.value)


def _login(env: dict[str, Any], pw: str = "pw") -> dict[str, Any]:
    return {"user": "reader", "password_file": str(env["dir"] / pw)}


def test_a_node_that_does_not_exist(tmp_path: Path, secure_dcs: dict[str, Any]) -> None:
    msg = _start(tmp_path, secure_dcs, {"ns=2;s=10HAH50CT001": "ns=2;s=10HAH50CT999"},
                 **_login(secure_dcs))
    assert "signals.T_sh_out: node ns=2;s=10HAH50CT999 does not exist" in msg


def test_a_string_where_a_number_is_expected(tmp_path: Path,
                                             secure_dcs: dict[str, Any]) -> None:
    msg = _start(tmp_path, secure_dcs, {"ns=2;s=10HAH50CT001": "ns=2;s=DCS.scenario"},
                 **_login(secure_dcs))
    assert "signals.T_sh_out: node ns=2;s=DCS.scenario has data type String, not a number" \
        in msg


def test_a_security_policy_the_server_does_not_offer(tmp_path: Path,
                                                     secure_dcs: dict[str, Any]) -> None:
    e = secure_dcs
    msg = _start(tmp_path, e, security="Basic256Sha256,Sign", certificate=str(e["cert"]),
                 private_key=str(e["key"]), **_login(e))
    assert "security Basic256Sha256,Sign is not offered" in msg
    assert "None" in msg and "Basic256Sha256,SignAndEncrypt" in msg  # what it offers


def test_a_wrong_password(tmp_path: Path, secure_dcs: dict[str, Any]) -> None:
    msg = _start(tmp_path, secure_dcs, **_login(secure_dcs, "badpw"))
    assert "rejected user 'reader': wrong user name or password" in msg


def test_an_untrusted_certificate(tmp_path: Path, secure_dcs: dict[str, Any]) -> None:
    e = secure_dcs
    msg = _start(tmp_path, e, security="Basic256Sha256,SignAndEncrypt",
                 certificate=str(e["bad_cert"]), private_key=str(e["bad_key"]), **_login(e))
    assert "certificate not trusted (BadCertificateUntrusted)" in msg


def test_serve_says_it_in_one_line_and_exits_2(tmp_path: Path,
                                              secure_dcs: dict[str, Any]) -> None:
    e = secure_dcs
    tags = tmp_path / "t.tags.toml"
    write_tagmap(f"opc.tcp://127.0.0.1:{e['port']}/", tags, **_login(e, "badpw"))
    site = tmp_path / "site.toml"
    site.write_text(f'[services.opcua]\ntags = "{tags}"\nconnect_timeout_s = 3.0\n')
    p = subprocess.run([sys.executable, "-m", "hrsg.commands.serve", "opcua", "--config",
                        str(site)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert lines[0].startswith("hrsg serve: error: ") and "wrong user name or password" \
        in lines[0] and str(tags) in lines[0]


def test_the_tag_map_is_checked_before_any_connection(tmp_path: Path) -> None:
    from pipeline.errors import ConfigError
    from pipeline.historian.tagmap import parse_tagmap

    base = '[source]\nformat = "opcua"\nendpoint = "opc.tcp://h:4840/"\n'
    sig = '\n[signals.T_sh_out]\nnode = "ns=2;s=X"\nunit = "degC"\n'
    cases = {
        '[source]\nformat = "opcua"\n' + sig: "endpoint",
        base + 'security = "Basic256Sha256,SignAndEncrypt"\n' + sig: "needs certificate",
        base + 'security = "Aes256,Sign"\n' + sig: "expected None, Basic256Sha256",
        base + 'password = "x"\n' + sig: "never goes in the tag map",
        base + '\n[signals.T_sh_out]\nnode = "nonsense"\nunit = "degC"\n': "neither a NodeId",
        base + '\n[signals.T_sh_out]\nunit = "degC"\n': "missing key 'node'",
        base + "publishing_interval_ms = 0\n" + sig: "must be a number > 0",
    }
    for text, want in cases.items():
        with pytest.raises(ConfigError) as ei:
            parse_tagmap(text, path="site/u.tags.toml")
        assert want in str(ei.value) and "site/u.tags.toml" in str(ei.value), str(ei.value)
    tm = parse_tagmap(base + '\n[signals.T_sh_out]\nnode = "/0:Objects/2:DCS/2:T"\n'
                      'unit = "degF"\n', path="u.toml")
    assert tm.source.opcua is not None and tm.signals["T_sh_out"].node == "/0:Objects/2:DCS/2:T"


def _wait_connected(run: Run, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not run.svc.link.connected:
        time.sleep(0.02)
    time.sleep(0.2)  # the initial values are in


def test_while_running_a_string_marks_the_tick_bad(tmp_path: Path,
                                                   secure_dcs: dict[str, Any]) -> None:
    """Not at start-up but in the stream: an event, the tick's signal bad, no crash."""
    dcs = secure_dcs["dcs"]
    p = tmp_path / "t.tags.toml"
    write_tagmap(f"opc.tcp://127.0.0.1:{secure_dcs['port']}/", p, sampling_interval_ms=20.0,
                 publishing_interval_ms=20.0, **_login(secure_dcs))
    run = Run(source_cfg(p, end="+19s")).start()
    _wait_connected(run)
    for k in range(20):
        if k == 10:
            dcs.write(10, value="I/O fault", j=0)  # T_sh_out: a String on a Double node
        else:
            dcs.write(k)
        time.sleep(0.005)
    samples, raws, events, res = run.finish()
    assert [s.seq for s in samples] == list(range(20))
    bad = [s for s in samples if s.quality["T_sh_out"] != "good"]
    assert [s.t_ns for s in bad] == [T0 + 10 * SEC]
    assert bad[0].values["T_sh_out"] is None and bad[0].quality["T_sh_out"] == "bad"
    assert all(s.quality["T_dsh_out"] == "good" for s in samples)
    ev = [e for e in events if e.kind == "opcua.not_a_number"]
    assert len(ev) == 1 and ev[0].data["signal"] == "T_sh_out"
    assert res["not_numbers"] == 1 and res["dropped"] == 1
    raw = next(r for r in raws if r.t_ns == T0 + 10 * SEC and r.signal == "T_sh_out")
    assert raw.value is None and raw.text == "I/O fault"
