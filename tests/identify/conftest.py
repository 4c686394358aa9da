"""Fixtures of the identification tests: fits shared across test modules (session scope,
so each expensive fit runs once)."""

from __future__ import annotations

from typing import Any

import pytest

from pipeline.identify import FitOptions, FitResult, NarxOptions, fit_ticks
from tests.identify.plants import PAPER_TRUE, paper_run


@pytest.fixture(scope="session")
def paper_data() -> tuple[Any, ...]:
    """6 h of the paper model with PAPER_TRUE, measured with noise."""
    return paper_run(hours=6.0, seed=1, params=PAPER_TRUE)


@pytest.fixture(scope="session")
def paper_fit(paper_data: tuple[Any, ...]) -> FitResult:
    sig, t_ns, v, q, _ = paper_data
    return fit_ticks(sig, t_ns, v, q, FitOptions(narx=NarxOptions(enabled=False)))
