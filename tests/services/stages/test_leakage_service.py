"""The leak-detector service on the in-memory bus with a manual clock: the t_ns join with
the estimator, the leak found against the simulation's truth, the acknowledge/shelve
queryable, the warm-up of a live feed without a model."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any

import msgspec
import pytest

from pipeline import estimator as est
from pipeline import leakage
from pipeline.messages import Event, encode
from services.runtime.service import END_KIND
from services.stages.estimator import build as build_estimator
from services.stages.leakage import build as build_leakage
from services.stages.model import RunModel
from services.transport import keys
from services.transport.bus import Reply
from tests.estimator.paper_sim import SimSpec, simulate
from tests.services.stages.model_helpers import Harness, run_config, samples, train_model

NS = 10**9
ONSET_S = 900.0
LEAK = 0.5


@pytest.fixture(scope="module")
def rm() -> RunModel:
    return train_model()


@pytest.fixture(scope="module")
def leak_sim():  # type: ignore[no-untyped-def]
    return simulate(SimSpec(n=2400, seed=2, gt_amp_c=15.0, leak_kg_s=LEAK, leak_on_s=ONSET_S))


def _reference(rm: RunModel, ss: list[Any], drop: set[int]) -> list[bytes]:
    """The pure cores, joined by hand: the estimate of tick k, or None where it is missing."""
    ecfg, lcfg = rm.estimator_config(), rm.leak_config()
    es, ls = est.init(ecfg), leakage.init(lcfg)
    out = []
    for k, s in enumerate(ss):
        es, eo = est.step(ecfg, es, s.t_ns, s.values, s.quality)
        f, v = (None, None) if k in drop else (eo.leak_kg_s, eo.var_leak)
        ls, lo = leakage.step(lcfg, ls, s.t_ns, s.values, s.quality, f, v)
        out.append(encode(lo.message(k)))
    return out


@pytest.mark.parametrize("order", ["estimates_first", "samples_first", "interleaved"])
def test_join_by_t_ns_does_not_depend_on_arrival_order(rm: RunModel, leak_sim,  # type: ignore[no-untyped-def]
                                                       order: str) -> None:
    ss = samples(leak_sim)[:1200]
    ecfg = rm.estimator_config()
    st = est.init(ecfg)
    ests = []
    for k, s in enumerate(ss):
        st, eo = est.step(ecfg, st, s.t_ns, s.values, s.quality)
        ests.append(encode(eo.message(k)))
    drop = {400, 401, 950}  # the estimator skipped these ticks
    sent = [(k, e) for k, e in enumerate(ests) if k not in drop]
    h = Harness(run_config(rm, services=("estimator", "leakage")), [build_leakage])
    if order == "estimates_first":
        for _, e in sent:
            h.estimate_pub.put(e)
        h.feed(ss)
    elif order == "samples_first":
        h.feed(ss)
        for _, e in sent:
            h.estimate_pub.put(e)
    else:
        it = iter(sent)
        for k, s in enumerate(ss):
            h.sample_pub.put(encode(s))
            if k % 3 == 0:  # estimates lag behind, in bursts
                for _ in range(3):
                    nxt = next(it, None)
                    if nxt is not None:
                        h.estimate_pub.put(nxt[1])
            if k % 200 == 0:
                h.poll(1)
        for _, e in it:
            h.estimate_pub.put(e)
    h.poll(3)
    h.end(ss[-1])
    assert h.got["leak"] == _reference(rm, ss, drop)
    svc = h.services[0]
    assert svc.result()["missing"] == {"estimate": len(drop)} and svc.dropped == 0


def test_an_estimate_for_no_sample_is_rejected(rm: RunModel, leak_sim) -> None:  # type: ignore[no-untyped-def]
    ss = samples(leak_sim)[:20]
    ecfg = rm.estimator_config()
    _st, eo = est.step(ecfg, est.init(ecfg), ss[0].t_ns, ss[0].values, ss[0].quality)
    h = Harness(run_config(rm, services=("estimator", "leakage")), [build_leakage])
    bogus = msgspec.structs.replace(eo.message(0), t_ns=ss[5].t_ns + 1)  # between ticks
    h.estimate_pub.put(encode(bogus))
    h.feed(ss)
    h.event_pub.put(encode(Event(t_ns=ss[-1].t_ns, source="estimator", kind=END_KIND,
                                 severity="info", text="estimator finished")))
    h.end(ss[-1])
    assert len(h.leaks()) == 20 and h.services[0].dropped == 1
    assert [e.kind for e in h.events("leakage")].count("message.rejected") == 1


def test_the_simulated_leak_is_confirmed_with_its_size(rm: RunModel, leak_sim) -> None:  # type: ignore[no-untyped-def]
    ss = samples(leak_sim)
    h = Harness(run_config(rm), [build_leakage, build_estimator])
    h.feed(ss)
    h.end(ss[-1])
    ls = h.leaks()
    assert [x.seq for x in ls] == list(range(len(ss)))
    t0 = ss[0].t_ns
    confirmed = [x.t_ns for x in ls if x.state == "confirmed"]
    assert confirmed, "leak never confirmed"
    delay_s = (confirmed[0] - t0) / NS - ONSET_S
    assert 0 <= delay_s <= 120  # issue 4: a leak >= 0.3 kg/s confirmed within 120 s
    assert all(x.state == "normal" for x in ls[: int(ONSET_S)])
    after10 = [x.leak_kg_s for x in ls if x.t_ns - t0 >= (ONSET_S + 600) * NS]
    assert all(abs(v - LEAK) <= 0.1 * LEAK for v in after10)  # within 10 % after 10 min
    kinds = [e.kind for e in h.events("leakage")]
    assert kinds[0] == "leak.setup"
    assert kinds.index("leak.suspected") < kinds.index("leak.confirmed")
    conf = next(e for e in h.events("leakage") if e.kind == "leak.confirmed")
    assert conf.severity == "alarm" and conf.t_ns == confirmed[0]
    assert h.services[0].result()["first_confirmed_t_ns"] == confirmed[0]


def _query(h: Harness, selector: str, payload: dict[str, Any] | bytes | None = None
           ) -> Reply:
    """A get from another thread while this one polls the services (as Zenoh would)."""
    body = payload if isinstance(payload, bytes | None) else json.dumps(payload).encode()
    with ThreadPoolExecutor(1) as ex:
        fut = ex.submit(h.bus.get, selector, body, 5.0)
        while not fut.done():
            h.poll(1)
        replies = fut.result()
    assert len(replies) == 1
    return replies[0]


def test_acknowledge_shelve_unshelve_through_the_queryable(rm: RunModel, leak_sim  # type: ignore[no-untyped-def]
                                                           ) -> None:
    ss = samples(leak_sim)
    h = Harness(run_config(rm), [build_leakage, build_estimator])
    k = int(ONSET_S) + 200
    h.feed(ss[:k])
    assert h.leaks()[-1].state == "confirmed" and not h.leaks()[-1].acknowledged
    ack = keys.leak_ack()

    # Malformed requests: error replies, nothing queued.
    for sel, body in ((f"{ack}?op=explode", None), (f"{ack}?op=shelve", None),
                      (ack, {"op": "shelve", "duration_s": -5}), (ack, b"{not json")):
        r = _query(h, sel, body)
        assert not r.ok and not json.loads(r.payload)["ok"], (sel, body)
    st = json.loads(_query(h, f"{ack}?op=status").payload)
    assert st["ok"] and st["status"]["state"] == "confirmed" and st["status"]["annunciated"]

    r = _query(h, f"{ack}?op=ack;user=jdoe", {"note": "field check ordered"})
    assert r.ok and json.loads(r.payload)["queued"]
    assert not h.leaks()[-1].acknowledged  # takes effect at the next tick, not before
    h.feed(ss[k:k + 1])
    ev = [e for e in h.events("leakage") if e.kind == "leak.acknowledged"]
    assert len(ev) == 1 and ev[0].t_ns == ss[k].t_ns
    assert ev[0].data["user"] == "jdoe" and ev[0].data["note"] == "field check ordered"
    assert h.leaks()[-1].acknowledged and h.leaks()[-1].state == "confirmed"

    r = _query(h, ack, {"op": "shelve", "duration_s": 600, "user": "jdoe"})
    assert r.ok
    h.feed(ss[k + 1:k + 2])
    sh = [e for e in h.events("leakage") if e.kind == "leak.shelved"]
    assert len(sh) == 1 and sh[0].data["until_t_ns"] == ss[k + 1].t_ns + 600 * NS
    h.feed(ss[k + 2:k + 302])
    assert all(x.shelved for x in h.leaks()[-300:])
    r = _query(h, f"{ack}?op=unshelve;user=kim")
    assert r.ok
    h.feed(ss[k + 302:k + 303])
    un = [e for e in h.events("leakage") if e.kind == "leak.unshelved"]
    assert len(un) == 1 and un[0].data["user"] == "kim" and not h.leaks()[-1].shelved
    # Nothing to do is recorded too.
    _query(h, f"{ack}?op=unshelve;user=kim")
    h.feed(ss[k + 303:k + 304])
    assert [e for e in h.events("leakage") if e.kind == "leak.command"][-1].data["op"] == \
        "unshelve"
    h.end(ss[k + 303])
    assert h.services[0].result()["commands_applied"] == 4
    assert h.bus.get(f"{ack}?op=status", None, 0.2) == []  # gone with the service


def test_warm_up_on_a_live_feed_without_a_model(leak_sim) -> None:  # type: ignore[no-untyped-def]
    """No model and no input file: both services buffer 12 minutes, identify the same model
    from them, and detect the leak that starts after."""
    from tests.services.stages.model_helpers import with_sensor_noise

    sim = with_sensor_noise(simulate(SimSpec(n=2400, seed=2, gt_amp_c=15.0, leak_kg_s=LEAK,
                                             leak_on_s=ONSET_S)), 2)
    ss = samples(sim)
    cfg = replace(run_config(None, model={"fit_hours": 0.2}),
                  services=("tail", "estimator", "leakage"))  # a live tail, no replay file
    h = Harness(cfg, [build_leakage, build_estimator])
    h.feed(ss)
    h.end(ss[-1])
    warm = int(0.2 * 3600)
    ls = h.leaks()
    assert all(x.fault == "warming_up" and x.state == "normal" for x in ls[:warm])
    assert all(x.fault != "warming_up" for x in ls[warm:])
    ready = [e for e in h.events() if e.kind == "model.ready"]
    setup = [e for e in h.events() if e.kind == "leak.setup"]
    assert next(e.kind for e in h.events("estimator")) == "model.warmup"
    assert len(ready) == 1 and len(setup) == 1 and ready[0].t_ns == setup[0].t_ns \
        == ss[warm].t_ns
    assert ready[0].data["sha256"] == setup[0].data["model_sha256"]
    assert ready[0].data["source"] == "fit"
    confirmed = [x.t_ns for x in ls if x.state == "confirmed"]
    assert confirmed and 0 <= (confirmed[0] - ss[0].t_ns) / NS - ONSET_S <= 120
