"""CUSUM drift and threshold from a target false-alarm rate.

One-sided CUSUM on the flow residual ``r`` (kg/s), one update per tick::

    S_k = max(0, S_{k-1} + r_k - nu)          alarm when S_k >= h

Drift: ``nu = delta / 2`` for a design leak ``delta``: the reference value that makes the
CUSUM the sequential likelihood-ratio test between residual means 0 and ``delta`` (Page 1954).

Threshold: the in-control average run length (ARL0, ticks between false alarms) of the
target rate ``a`` per day at ticks of ``T`` seconds is ``ARL0 = 86400 / (a T)``; ``h`` solves
``ARL(mu=0; nu, h, sigma) = ARL0``. The ARL of Gaussian increments is computed with the
Markov chain of Brook and Evans (1972): ``S`` on ``[0, h)`` in ``m`` cells of width
``w = h / (m - 1/2)`` (cell 0 = ``[0, w/2)`` holds the atom at zero, cell ``j`` is centred on
``j w``), transition probabilities from the normal CDF::

    P(j | i) = Phi((j w + w/2 - i w + nu - mu) / sigma) - Phi((j w - w/2 - i w + nu - mu) / sigma)
    P(0 | i) = Phi((w/2 - i w + nu - mu) / sigma)
    ARL = [(I - Q)^-1 1]_0

(``m = 90``: within 0.1 % of ``m = 400``; tested against Monte Carlo). Siegmund's closed form
``ARL ~ (exp(-2 d b) + 2 d b - 1) / (2 d^2)``, ``d = (mu - nu)/sigma``, ``b = h/sigma + 1.166``,
is kept as :func:`arl_siegmund`; it is good for ``nu <= sigma`` and optimistic beyond.

Plant residuals are autocorrelated (valve and meter dynamics, historian interpolation). A
CUSUM sums them, so what matters is the variance of their sum per tick, the long-run
variance ``sigma_lr^2`` (identified by batch means in :func:`fit_valve_curve`): the chain
is evaluated with ``sigma_lr`` in place of ``sigma``, the Brownian limit of the CUSUM of a
weakly dependent sequence. For AR(1) residuals this errs on the safe side (a longer true
ARL0 than targeted; see the tests).
"""

from __future__ import annotations

import functools
import math

import numpy as np

SIEGMUND_RHO = 1.166  # overshoot correction of Siegmund's approximation [sigma]
SECONDS_PER_DAY = 86400.0
CELLS = 90  # Markov-chain cells on [0, h); small enough for single-threaded LAPACK


def arl(mu: float, nu: float, h: float, sigma: float, cells: int = CELLS) -> float:
    """Average run length in ticks of the CUSUM with drift ``nu`` and threshold ``h`` for
    i.i.d. Gaussian residuals of mean ``mu`` and std ``sigma`` (all kg/s), starting at 0
    (Brook-Evans Markov chain, module docstring)."""
    from scipy.special import ndtr  # imported when used: scipy pulls in argparse

    if h <= 0.0:
        return 1.0
    w = h / (cells - 0.5)
    c = np.arange(cells) * w  # cell centres
    shift = nu - mu
    # upper edges of the target cells relative to each source centre, in sigma units
    up = (c[None, :] + 0.5 * w - c[:, None] + shift) / sigma
    lo = (c[None, :] - 0.5 * w - c[:, None] + shift) / sigma
    Q = ndtr(up) - ndtr(lo)
    Q[:, 0] = ndtr(up[:, 0])  # everything that falls to or below zero
    try:
        L0 = float(np.linalg.solve(np.eye(cells) - Q, np.ones(cells))[0])
    except np.linalg.LinAlgError:  # S never leaves zero (a drift of > 8 sigma): never crosses
        return math.inf
    # An ARL is >= 1; anything else is the solve breaking down on a chain that all but never
    # leaves zero (I - Q singular to working precision): as good as never.
    return L0 if math.isfinite(L0) and L0 >= 1.0 else math.inf


def arl_siegmund(mu: float, nu: float, h: float, sigma: float) -> float:
    """Siegmund's (1985) approximation of the same ARL (reference; see module docstring)."""
    d = (mu - nu) / sigma
    b = h / sigma + SIEGMUND_RHO
    if abs(d) < 1e-9:
        return b * b
    return (math.exp(-2.0 * d * b) + 2.0 * d * b - 1.0) / (2.0 * d * d)


def arl0_ticks(false_alarms_per_day: float, period_s: float) -> float:
    """Target in-control average run length, ticks: ``86400 / (rate * period)``."""
    return SECONDS_PER_DAY / (false_alarms_per_day * period_s)


@functools.lru_cache(maxsize=256)
def threshold(arl0: float, nu: float, sigma: float, sigma_lr: float | None = None) -> float:
    """CUSUM threshold ``h`` (kg/s) with in-control ARL ``arl0`` ticks (module docstring):
    the chain is evaluated with ``sigma_lr`` (default ``sigma``). Never below ``sigma``.
    Memoised per arguments (a pure function: the same value whether remembered or not); a
    threshold computed in another process is passed in, not planted here
    (``detector.init(cfg, h=...)``).
    """
    return _threshold(arl0, nu, sigma, sigma_lr)


def _threshold(arl0: float, nu: float, sigma: float, sigma_lr: float | None) -> float:
    from scipy.optimize import brentq  # imported when used: scipy pulls in argparse

    s = sigma if sigma_lr is None else max(sigma_lr, sigma)
    if not (arl0 > 1.0 and nu > 0.0 and sigma > 0.0):
        raise ValueError("cusum threshold needs arl0 > 1, nu > 0, sigma > 0")
    target = math.log(arl0)

    def gap(h: float) -> float:
        return math.log(arl(0.0, nu, h, s)) - target

    lo = 1e-6 * s
    if gap(lo) >= 0.0:  # the drift alone keeps false alarms rarer than the target
        return sigma
    hi = s
    while gap(hi) < 0.0:
        hi *= 2.0
        if hi > 1e6 * s:
            raise ValueError("cusum threshold: no h reaches the target ARL0")
    h = brentq(gap, lo, hi, xtol=1e-6 * s, rtol=1e-8)
    return max(float(h), sigma)


def detection_delay_ticks(leak: float, nu: float, h: float, sigma: float) -> float:
    """Expected ticks from a step of ``leak`` (kg/s) at S = 0 to ``S >= h`` (ARL1)."""
    return arl(leak, nu, h, sigma)
