"""CUSUM drift and threshold from a target false-alarm rate.

One-sided CUSUM on the flow residual ``r`` (kg/s), one update per tick::

    S_k = max(0, S_{k-1} + r_k - nu)          alarm when S_k >= h

Drift: ``nu = delta / 2`` for a design leak ``delta`` (the reference value that makes the
CUSUM the sequential likelihood-ratio test between mean 0 and mean ``delta``, Page 1954).

Threshold: Siegmund's (1985) approximation of the average run length of a CUSUM with
Gaussian increments of mean ``mu`` and standard deviation ``sigma`` (per tick)::

    ARL(mu) = (exp(-2 d b) + 2 d b - 1) / (2 d^2),   d = (mu - nu) / sigma,
                                                     b = h / sigma + 1.166

Under normal operation (``mu = 0``) this is the mean time between false alarms, ARL0 ticks.
For a target rate of ``a`` false alarms per day at ticks of ``T`` s, ``ARL0 = 86400 / (a T)``,
and with ``k = nu / sigma`` the equation ``(exp(x) - x - 1) / (2 k^2) = ARL0``, ``x = 2 k b``,
is solved for ``x`` (monotone, bracketed), then ``h = sigma (x / (2k) - 1.166)``.

Plant residuals are autocorrelated (valve and meter dynamics, historian interpolation): a
CUSUM sums them, so the sum's variance per tick, the long-run variance ``sigma_lr^2``, is what
matters (the CUSUM of a weakly dependent sequence behaves like that of independent
increments of variance ``sigma_lr^2``). We use ``sigma_lr`` in ``d`` and ``b``, and keep the
overshoot correction on the per-tick scale, ``b = h / sigma_lr + 1.166 sigma / sigma_lr``:
smaller than Siegmund's for correlated data, hence a larger ``h`` (conservative); equal to
it for independent data (``sigma_lr = sigma``).
"""

from __future__ import annotations

import math

from scipy.optimize import brentq

SIEGMUND_RHO = 1.166  # overshoot correction of Siegmund's approximation [sigma]
SECONDS_PER_DAY = 86400.0


def arl(mu: float, nu: float, h: float, sigma: float, sigma_lr: float | None = None) -> float:
    """Average run length in ticks of the CUSUM (drift ``nu``, threshold ``h``, all kg/s)
    for residuals of mean ``mu``, per-tick std ``sigma`` and long-run std ``sigma_lr``."""
    s_lr = sigma if sigma_lr is None else sigma_lr
    d = (mu - nu) / s_lr
    b = h / s_lr + SIEGMUND_RHO * sigma / s_lr
    if abs(d) < 1e-9:
        return b * b
    return (math.exp(-2.0 * d * b) + 2.0 * d * b - 1.0) / (2.0 * d * d)


def arl0_ticks(false_alarms_per_day: float, period_s: float) -> float:
    """Target in-control average run length, ticks: ``86400 / (rate * period)``."""
    return SECONDS_PER_DAY / (false_alarms_per_day * period_s)


def threshold(arl0: float, nu: float, sigma: float, sigma_lr: float | None = None) -> float:
    """CUSUM threshold ``h`` (kg/s) giving an in-control ARL of ``arl0`` ticks (docstring).

    Never below ``sigma`` (one tick of noise must not decide).
    """
    s_lr = sigma if sigma_lr is None else sigma_lr
    if not (arl0 > 1.0 and nu > 0.0 and sigma > 0.0 and s_lr > 0.0):
        raise ValueError("cusum threshold needs arl0 > 1, nu > 0, sigma > 0")
    k = nu / s_lr
    target = arl0 * 2.0 * k * k
    # g(x) = exp(x) - x - 1 is increasing for x > 0; bracket its root of g(x) = target.
    hi = max(1.0, math.log(target + 1.0) + 2.0)
    while math.expm1(hi) - hi < target:
        hi *= 2.0
    x = brentq(lambda t: math.expm1(t) - t - target, 1e-12, hi, xtol=1e-12)
    h = s_lr * (x / (2.0 * k) - SIEGMUND_RHO * sigma / s_lr)
    return max(h, sigma)


def detection_delay_ticks(leak: float, nu: float, h: float, sigma: float,
                          sigma_lr: float | None = None) -> float:
    """Expected ticks from onset to ``S >= h`` for a step leak ``leak`` (kg/s) (ARL1)."""
    return arl(leak, nu, h, sigma, sigma_lr)
