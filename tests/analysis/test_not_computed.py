"""The "not computed" note says why a KPI is null: the services a recording lacked, or, for
false alarms per day, a truth with a leak on every tick (no leak-free time to count over)."""

from __future__ import annotations

import numpy as np

from pipeline import kpi
from pipeline.report.analysis import _not_computed


def _leak(truth_from_s: float) -> dict[str, object]:
    t = np.arange(0.0, 3600.0)
    alarm = t >= 1800.0
    return kpi.leak_kpis(t, alarm, leak_est_kg_s=np.where(alarm, 0.5, 0.0),
                         truth_t_s=np.array([0.0, truth_from_s]),
                         truth_leak_kg_s=np.array([0.0 if truth_from_s > 0 else 0.5, 0.5]))


def test_a_leak_on_every_tick_names_the_data_not_the_services() -> None:
    k = _leak(0.0)
    assert k["false_alarms_per_day"] is None and k["leak_free_s"] == 0
    notes = _not_computed(k, "recorder,leakage,replay")
    assert len(notes) == 1
    assert "no leak-free time" in notes[0] and "the recording ran" not in notes[0]


def test_leak_free_time_gives_a_rate_and_no_note() -> None:
    k = _leak(1700.0)
    assert k["false_alarms_per_day"] == 0.0  # no alarm before the onset
    assert _not_computed(k, "recorder,leakage,replay") == []


def test_a_kpi_without_its_service_still_names_the_services() -> None:
    k = {**_leak(1700.0), "rmse_c": None}
    (note,) = _not_computed(k, "recorder,replay")
    assert "the recording ran recorder, replay" in note and "RMSE" in note
