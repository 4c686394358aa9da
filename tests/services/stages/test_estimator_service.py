"""The estimator service on the in-memory bus with a manual clock: one estimate per tick,
what the core computes, bad messages counted and skipped, few events, end of stream."""

from __future__ import annotations

import itertools
import json

import msgspec
import numpy as np
import pytest

from pipeline import estimator as est
from pipeline.messages import PlantSample, encode
from services.stages.estimator import EstimatorService
from services.stages.estimator import build as build_estimator
from services.stages.model import RunModel
from services.transport import keys
from tests.estimator.paper_sim import SimSpec, simulate
from tests.services.stages.model_helpers import Harness, finite, run_config, samples, train_model

NS = 10**9


@pytest.fixture(scope="module")
def rm() -> RunModel:
    return train_model()


@pytest.fixture(scope="module")
def leak_sim():  # type: ignore[no-untyped-def]
    return simulate(SimSpec(n=2400, seed=2, gt_amp_c=15.0, leak_kg_s=0.5, leak_on_s=900.0))


def test_one_estimate_per_tick_as_the_core_computes_it(rm: RunModel, leak_sim) -> None:  # type: ignore[no-untyped-def]
    ss = samples(leak_sim)
    h = Harness(run_config(rm, services=("estimator",)), [build_estimator])
    h.feed(ss)
    h.end(ss[-1])
    es = h.estimates()
    assert [e.seq for e in es] == list(range(len(ss)))
    assert [e.t_ns for e in es] == [s.t_ns for s in ss]
    # The shell adds nothing: the same messages as the pure core on the same config.
    ecfg = rm.estimator_config()
    st = est.init(ecfg)
    for k, s in enumerate(ss):
        st, out = est.step(ecfg, st, s.t_ns, s.values, s.quality)
        assert encode(out.message(k)) == h.got["estimate"][k]
    # Against the simulation's truth: the filter beats its sensor (0.3 degC) and finds the
    # leak (0.5 kg/s from 900 s) within 10 % ten minutes after the onset.
    x1 = np.array([e.x1 for e in es])
    assert float(np.sqrt(np.mean((x1 - leak_sim.x1) ** 2))) < 0.3 / 2
    f = np.array([e.leak_kg_s for e in es])
    assert np.all(f[: 900] < 0.1)
    assert np.all(np.abs(f[1500:] - 0.5) < 0.05)
    assert all(finite(e.x1, e.x2, e.leak_kg_s, *e.var.values()) for e in es)
    ev = h.events("estimator")
    assert ev[0].kind == "model.ready" and ev[0].data["sha256"] == rm.sha256
    assert ev[0].data["source"] == "fit" and ev[-1].kind == "service.end"
    assert ev[-1].data["processed"] == len(ss)


def test_bad_and_out_of_order_samples_are_counted_and_skipped(rm: RunModel, leak_sim  # type: ignore[no-untyped-def]
                                                            ) -> None:
    ss = samples(leak_sim)[:300]
    h = Harness(run_config(rm, services=("estimator",)), [build_estimator])
    pub = h.sample_pub
    for s in ss[:100]:
        pub.put(encode(s))
    pub.put(b"\x00 not json")
    pub.put(json.dumps({"t_ns": 1, "seq": "x"}).encode())  # wrong types
    pub.put(encode(ss[50]))  # an old tick again
    pub.put(encode(PlantSample(t_ns=ss[99].t_ns - 1, seq=100, values={}, quality={})))
    for s in ss[100:]:
        pub.put(encode(s))
    h.poll(5)
    h.end(ss[-1])
    svc = h.services[0]
    assert svc.dropped == 4 and svc.processed == len(ss)
    assert [e.t_ns for e in h.estimates()] == [s.t_ns for s in ss]
    rejected = [e for e in h.events("estimator") if e.kind == "message.rejected"]
    assert len(rejected) == 4 and all(e.data["key"] == keys.sample() for e in rejected)


def test_gate_rejections_are_summarised_not_one_event_per_tick(rm: RunModel) -> None:
    """Spikes every 7 s on T_sh_out for 40 minutes: hundreds of gate rejections, a handful
    of events whose counts add up to exactly the rejections in the estimate stream."""
    sim = simulate(SimSpec(n=2400, seed=6, gt_amp_c=15.0))
    sim.values["T_sh_out"][100::7] += 12.0
    ss = samples(sim)
    h = Harness(run_config(rm, services=("estimator",)), [build_estimator])
    h.feed(ss)
    h.end(ss[-1])
    es = h.estimates()
    total = sum(e.rejected.count("T_sh_out") for e in es)
    assert total > 300
    rej = [e for e in h.events("estimator") if e.kind == "estimate.rejected"]
    assert len(rej) <= 2 * (2400 // 900 + 1)
    counted = sum(e.data["rows"].count("T_sh_out") if not e.data["summary"]
                  else e.data["counts"].get("T_sh_out", 0) for e in rej)
    assert counted == total
    inflated = [e for e in h.events("estimator") if e.kind == "estimate.inflated"]
    t = [e.t_ns for e in inflated if e.data["row"] == "T_sh_out"]
    assert all(b - a >= 60 * NS for a, b in itertools.pairwise(t))
    svc = h.services[0]
    assert isinstance(svc, EstimatorService)
    assert svc.result()["rejected"]["T_sh_out"] == total


def test_a_long_gap_restarts_the_filter_with_an_event(rm: RunModel, leak_sim) -> None:  # type: ignore[no-untyped-def]
    ss = samples(leak_sim)[:600]
    late = [msgspec.structs.replace(s, t_ns=s.t_ns + 3600 * NS) for s in ss[300:]]
    h = Harness(run_config(rm, services=("estimator",)), [build_estimator])
    h.feed(ss[:300] + late)
    h.end(late[-1])
    es = h.estimates()
    assert [e.reinitialised for e in es].count(True) == 2  # the start and after the gap
    assert es[300].reinitialised
    ev = [e for e in h.events("estimator") if e.kind == "estimate.reinitialised"]
    assert len(ev) == 1 and ev[0].t_ns == late[0].t_ns


def test_stop_after_the_replay_died_ends_cleanly(rm: RunModel, leak_sim) -> None:  # type: ignore[no-untyped-def]
    """A replay that fails (a damaged file) publishes no replay.end: after a stop request
    the service ends once the sample producer's token has gone, instead of waiting."""
    ss = samples(leak_sim)[:50]
    h = Harness(run_config(rm, services=("estimator",)), [build_estimator])
    h.feed(ss)
    svc = h.services[0]
    svc.request_stop()
    h.poll(3)
    assert h.running["estimator"]  # the replay is still alive: wait for it
    h.replay_token.close()
    h.poll(3)
    assert not h.running["estimator"]
    svc.stop()
    h.poll(1)
    assert h.events("estimator")[-1].kind == "service.end"
