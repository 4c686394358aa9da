"""The estimator and leak-detector services on real Zenoh over loopback (multicast scouting
off, explicit endpoints): samples in from another session, estimates and leak statuses out,
the leak acknowledged through the queryable from that other session."""

from __future__ import annotations

import json
import threading
import time

import msgspec
import pytest

from pipeline.messages import Event, LeakStatus, StateEstimate, encode
from services.runtime.service import REPLAY_END_KIND
from services.runtime.threads import ThreadsOutcome, run_in_threads
from services.stages.estimator import build as build_estimator
from services.stages.leakage import build as build_leakage
from services.transport import keys
from services.transport.clock import WallClock
from services.transport.zenoh_bus import ZenohBus, ZenohOptions, free_tcp_port
from tests.estimator.paper_sim import SimSpec, simulate
from tests.services.stages.model_helpers import run_config, samples, train_model

pytestmark = pytest.mark.zenoh


def test_services_over_zenoh_with_an_acknowledgement_from_another_session() -> None:
    rm = train_model()
    sim = simulate(SimSpec(n=1500, seed=2, gt_amp_c=15.0, leak_kg_s=0.5, leak_on_s=600.0))
    ss = samples(sim)
    cfg = run_config(rm)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = ZenohBus.open(ZenohOptions(listen=(ep,)))
    b = ZenohBus.open(ZenohOptions(connect=(ep,), listen=()))
    outcome: list[ThreadsOutcome] = []
    try:
        clock = WallClock()
        services = [build_leakage(cfg, a, clock), build_estimator(cfg, a, clock)]
        leak_sub = b.subscribe(keys.leak(), capacity=1 << 16)
        est_sub = b.subscribe(keys.estimate(), capacity=1 << 16)
        ev_sub = b.subscribe(keys.event(), capacity=1 << 16)
        runner = threading.Thread(target=lambda: outcome.append(run_in_threads(a, services)))
        runner.start()
        live = b.subscribe_liveliness(keys.health_all())
        up: set[str] = set()
        deadline = time.monotonic() + 10
        while up != {"estimator", "leakage"} and time.monotonic() < deadline:
            r = live.recv(0.5)
            if r is not None and r.kind == "put":
                up.add(keys.service_of_health(r.key) or "")
        assert up == {"estimator", "leakage"}
        pub = b.publisher(keys.sample())
        k = 900  # 300 s after the onset: confirmed
        for s in ss[:k]:
            pub.put(encode(s))
        leaks: list[LeakStatus] = []
        while len(leaks) < k:
            r = leak_sub.recv(10.0)
            assert r is not None, f"{len(leaks)} leak statuses"
            leaks.append(msgspec.json.decode(r.payload, type=LeakStatus))
        assert leaks[-1].state == "confirmed" and not leaks[-1].acknowledged
        replies = b.get(f"{keys.leak_ack()}?op=ack;user=op1", None, 5.0)
        assert len(replies) == 1 and replies[0].ok and json.loads(replies[0].payload)["queued"]
        for s in ss[k:]:
            pub.put(encode(s))
        b.publisher(keys.event()).put(encode(Event(
            t_ns=ss[-1].t_ns, source="replay", kind=REPLAY_END_KIND, severity="info",
            text="end", data={"last_seq": ss[-1].seq, "last_t_ns": ss[-1].t_ns})))
        runner.join(30)
        assert not runner.is_alive() and not outcome[0].errors
        while (r := leak_sub.recv(2.0)) is not None:
            leaks.append(msgspec.json.decode(r.payload, type=LeakStatus))
            if len(leaks) == len(ss):
                break
        assert [x.seq for x in leaks] == list(range(len(ss)))
        assert leaks[k].acknowledged and leaks[k].state == "confirmed"
        ests = []
        while len(ests) < len(ss) and (r := est_sub.recv(5.0)) is not None:
            ests.append(msgspec.json.decode(r.payload, type=StateEstimate))
        assert [e.t_ns for e in ests] == [s.t_ns for s in ss]
        events = []
        while (r := ev_sub.recv(1.0)) is not None:
            events.append(msgspec.json.decode(r.payload, type=Event))
        acks = [e for e in events if e.kind == "leak.acknowledged"]
        assert len(acks) == 1 and acks[0].data["user"] == "op1" and acks[0].t_ns == ss[k].t_ns
        assert {e.source for e in events if e.kind == "service.end"} == {"estimator", "leakage"}
        res = {r["name"]: r for r in outcome[0].results}
        assert res["estimator"]["estimates"] == len(ss) == res["leakage"]["statuses"]
        assert res["leakage"]["missing"] == {"estimate": 0}
    finally:
        b.close()
        a.close()

