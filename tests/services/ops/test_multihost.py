"""The multi-host deployment of docs/deployment.md, on one machine: a router, two "hosts"
(separate `hrsg up --only ...` processes, each with its own Zenoh client file, which
never listen: they can meet only through the router), mutual TLS with a throwaway CA made
by the shipped make-certs.sh, and the router's access control (a viewer may watch, not
publish; a node without a certificate of the CA is refused).

The shipped files in recordings/site/ are used as they are, with only the certificate
directory and the router's address replaced.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest

from pipeline.errors import InputError
from services.storage.mcap_store import verify
from services.transport import keys
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port
from tests.reliability.helpers import Recorded, finish, site_services, write_site
from tests.services.export import write_export

pytestmark = pytest.mark.zenoh
REPO = Path(__file__).resolve().parents[3]
SITE = REPO / "recordings" / "site"
HRSG = [sys.executable, "-m", "hrsg.cli"]


def _zenoh_file(name: str, tmp: Path, certs: Path, port: int) -> Path:
    text = (SITE / "zenoh" / name).read_text()
    text = text.replace("/etc/hrsg/tls", str(certs))
    text = text.replace("router.plant.local:7447", f"localhost:{port}")
    out = tmp / name
    out.write_text(text)
    return out


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed: "
                    "docs/deployment.md describes plain TCP")
def test_two_hosts_meet_through_a_tls_router_with_access_control(tmp_path: Path) -> None:
    certs = tmp_path / "tls"
    subprocess.run(["sh", str(SITE / "make-certs.sh"), str(certs), "localhost"], check=True,
                   capture_output=True)
    port = free_tcp_port()
    files = {n: _zenoh_file(f"{n}.json5", tmp_path, certs, port)
             for n in ("router", "host-historian", "host-pipeline", "host-viewer")}
    write_export(tmp_path / "unit1.csv", hours=0.25, seed=31)
    site = write_site(tmp_path / "site.toml", """
unit = "u1"
startup_timeout_s = 60.0
[replay]
file = "unit1.csv"
speed = 100.0
[record]
out = "run.mcap"
""")
    names = site_services(site)
    pipeline = [n for n in names if n not in ("replay", "recorder")]
    router = subprocess.Popen([*HRSG, "serve", "router", "--zenoh-config", str(files["router"]),
                               "--listen", f"tls/localhost:{port}"], cwd=REPO,
                              stderr=subprocess.PIPE, text=True)
    procs: list[subprocess.Popen[str]] = []
    viewer: ZenohBus | None = None
    try:
        time.sleep(1.0)
        # without a certificate of our CA: refused
        with pytest.raises(InputError, match="cannot open Zenoh session"):
            ZenohBus.open(ZenohOptions(mode="client", connect=(f"tcp/localhost:{port}",),
                                       listen=()))
        a = subprocess.Popen([*HRSG, "-q", "up", "--config", str(site), "--only",
                              "replay,recorder", "--zenoh-config", str(files["host-historian"])],
                             cwd=REPO, stderr=subprocess.PIPE, text=True)
        procs.append(a)
        if pipeline:
            b = subprocess.Popen([*HRSG, "-q", "up", "--config", str(site), "--only",
                                  ",".join(pipeline), "--zenoh-config",
                                  str(files["host-pipeline"])],
                                 cwd=REPO, stderr=subprocess.PIPE, text=True)
            procs.append(b)
        viewer = ZenohBus.open(ZenohOptions(config_file=str(files["host-viewer"])))
        sub = viewer.subscribe(keys.sample(), capacity=100_000)
        assert sub.recv(90.0) is not None  # the viewer watches, through the router
        forged = viewer.publisher(keys.command())
        for _ in range(20):
            forged.put(b'{"forged": true}')  # refused by the router's access control
            time.sleep(0.01)
        for p in procs:
            rc, err = finish(p, 120.0)
            assert rc == 0, err
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        if viewer is not None:
            viewer.close()
        router.terminate()
        router.wait(10)
    out = tmp_path / "run.mcap"
    assert verify(out).ok
    rec = Recorded.read([out])
    samples = rec.heads("sample")
    assert len(samples) == 901
    # host B's services got every sample through the router and answered each tick
    for n, stream in (("controller", "command"), ("gains", "gains")):
        if n in pipeline:
            assert [t for t, _ in rec.heads(stream)] == [t for t, _ in samples]
    commands = rec.by_topic.get(keys.command(), [])
    assert all(b"forged" not in p for p in commands)
    # both supervisors were on the bus: two pids beat on health/supervisor
    pids = {msgspec.json.decode(p)["pid"] for p in rec.by_topic[keys.health("u1", "supervisor")]}
    assert len(pids) == (2 if pipeline else 1)
