"""NARX correction of the DSH equation: a small network for ``dx2_NARX`` (DESIGN section 5).

One hidden layer of tanh units on delayed DSH outlet temperatures and delayed water flows::

    z   = [x2(t - a_1 T) ... x2(t - a_p T), w(t - b_1 T) ... w(t - b_q T)]      (p + q,)
    s   = (clip(z, lo, hi) - mean) / scale                                      (p + q,)
    h   = tanh(W1 s + b1)                                                       (hidden,)
    dx2_NARX = out_scale * (W2 . h + b2)                                        degC/s

``T`` is the fit's period, the lags ``a_i``/``b_j`` are integer tick counts (a lag 0 is the
current value), ``w = u + f`` is the water actually sprayed (kg/s). ``[lo, hi]`` is the range
of each input seen in training: outside it the network does not extrapolate, it holds the
correction of the nearest trained point. The correction is bounded
(``|dx2_NARX| <= out_scale (sum|W2| + |b2|)``), so a free-run never diverges because of it.

:class:`NarxModel` is callable with :func:`pipeline.plant.model.derivatives`' ``narx`` hook
signature ``(p, x1, x2, u, f, d)``. The delayed values come from ``d.narx_lags`` when ``d`` is
a :class:`LaggedDisturbances`; with a plain :class:`Disturbances` every delayed value is taken
equal to the current one (a quasi-steady history). Callers advance the history once per tick
with :meth:`NarxModel.push`, keeping it as explicit state.

Training (:func:`train_lm`) is Levenberg-Marquardt (``scipy.optimize.least_squares(method="lm")``)
over the network's weights with an analytic Jacobian, on equation-error targets: the part of
each measured one-tick change of x2 the physics does not explain, divided by ``T``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.plant.model import Disturbances, PaperParams

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class NarxLags:
    """History of the NARX inputs: row ``j - 1`` holds the value ``j`` ticks ago.

    x2: (H, ...) DSH outlet temperatures [degC]; w: (H, ...) water flows [kg/s]; H >= the
    largest lag. Trailing shape matches the state's (a scalar, or a batch of trajectories).
    """

    x2: FloatArray
    w: FloatArray


@dataclass(frozen=True)
class LaggedDisturbances(Disturbances):
    """:class:`Disturbances` that also carry the NARX history (``None``: quasi-steady)."""

    narx_lags: NarxLags | None = None


@dataclass(frozen=True, eq=False)
class NarxModel:
    """The network of the module docstring. Arrays are read-only numpy arrays."""

    x2_lags: tuple[int, ...]  # delays of x2 fed to the network [ticks of period_s]
    w_lags: tuple[int, ...]  # delays of the water flow u + f [ticks of period_s]
    period_s: float  # tick the lags count in [s]
    mean: FloatArray  # (p + q,) input centring [degC, kg/s]
    scale: FloatArray  # (p + q,) input scaling [degC, kg/s]
    W1: FloatArray  # (hidden, p + q) input weights
    b1: FloatArray  # (hidden,) hidden biases
    W2: FloatArray  # (hidden,) output weights
    b2: float  # output bias
    out_scale: float  # output scaling [degC/s]
    lo: FloatArray | None = None  # (p + q,) smallest input seen in training; None = no clip
    hi: FloatArray | None = None  # (p + q,) largest input seen in training
    info: dict[str, float] = field(default_factory=dict)  # training figures (for the report)

    @property
    def depth(self) -> int:
        """History length needed: the largest lag, at least 1."""
        return max(1, *self.x2_lags, *self.w_lags)

    @property
    def n_inputs(self) -> int:
        return len(self.x2_lags) + len(self.w_lags)

    @property
    def hidden(self) -> int:
        return int(self.W1.shape[0])

    # -- history ---------------------------------------------------------------------
    def initial_lags(self, x2: Any, w: Any) -> NarxLags:
        """A history as if x2 and w had been constant (steady state before the start)."""
        x2a = np.asarray(x2, dtype=float)
        wa = np.asarray(w, dtype=float)
        return NarxLags(
            x2=np.broadcast_to(x2a, (self.depth, *x2a.shape)).copy(),
            w=np.broadcast_to(wa, (self.depth, *wa.shape)).copy(),
        )

    def push(self, lags: NarxLags, x2: Any, w: Any) -> NarxLags:
        """The history one tick later: ``x2``, ``w`` are the values of the tick just ended."""
        return NarxLags(
            x2=np.concatenate([np.asarray(x2, dtype=float)[None], lags.x2[:-1]], axis=0),
            w=np.concatenate([np.asarray(w, dtype=float)[None], lags.w[:-1]], axis=0),
        )

    # -- evaluation ------------------------------------------------------------------
    def features(self, x2: Any, w: Any, lags: NarxLags | None) -> FloatArray:
        """z of the module docstring, shape (p + q, ...)."""
        x2a = np.asarray(x2, dtype=float)
        wa = np.asarray(w, dtype=float)
        shape = np.broadcast_shapes(x2a.shape, wa.shape)
        rows = []
        for lag in self.x2_lags:
            rows.append(x2a if lag == 0 or lags is None else lags.x2[lag - 1])
        for lag in self.w_lags:
            rows.append(wa if lag == 0 or lags is None else lags.w[lag - 1])
        return np.stack([np.broadcast_to(r, shape) for r in rows], axis=0)

    def clip(self, z: FloatArray) -> FloatArray:
        """z limited to the training range [lo, hi] (per input, along axis 0)."""
        if self.lo is None or self.hi is None:
            return z
        shape = (-1,) + (1,) * (z.ndim - 1)
        out: FloatArray = np.clip(z, self.lo.reshape(shape), self.hi.reshape(shape))
        return out

    def evaluate(self, z: FloatArray) -> FloatArray:
        """dx2_NARX [degC/s] of features z (p + q, ...)."""
        z = self.clip(z)
        s = (z - self.mean.reshape((-1,) + (1,) * (z.ndim - 1))) / self.scale.reshape(
            (-1,) + (1,) * (z.ndim - 1)
        )
        h = np.tanh(np.tensordot(self.W1, s, axes=(1, 0)) + self.b1.reshape(
            (-1,) + (1,) * (z.ndim - 1)
        ))
        y: FloatArray = self.out_scale * (np.tensordot(self.W2, h, axes=(0, 0)) + self.b2)
        return y

    def __call__(self, p: PaperParams, x1: Any, x2: Any, u: Any, f: Any, d: Disturbances) -> Any:
        """The ``narx`` hook of :func:`pipeline.plant.model.derivatives` [degC/s]."""
        lags = d.narx_lags if isinstance(d, LaggedDisturbances) else None
        y = self.evaluate(self.features(x2, np.asarray(u) + np.asarray(f), lags))
        return float(y) if y.ndim == 0 else y

    def bound(self) -> float:
        """Largest correction the network can give [degC/s]."""
        return float(self.out_scale * (np.sum(np.abs(self.W2)) + abs(self.b2)))

    # -- (de)serialisation ----------------------------------------------------------
    def as_dict(self) -> dict[str, Any]:
        return {
            "x2_lags": list(self.x2_lags),
            "w_lags": list(self.w_lags),
            "period_s": self.period_s,
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "W1": self.W1.tolist(),
            "b1": self.b1.tolist(),
            "W2": self.W2.tolist(),
            "b2": self.b2,
            "out_scale": self.out_scale,
            **({} if self.lo is None or self.hi is None
               else {"lo": self.lo.tolist(), "hi": self.hi.tolist()}),
            "info": dict(self.info),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NarxModel:
        """Inverse of :meth:`as_dict`; raises KeyError/ValueError on a malformed table."""
        x2_lags = tuple(int(v) for v in data["x2_lags"])
        w_lags = tuple(int(v) for v in data["w_lags"])
        n_in = len(x2_lags) + len(w_lags)
        W1 = np.asarray(data["W1"], dtype=float)
        if n_in == 0 or W1.ndim != 2 or W1.shape[1] != n_in:
            raise ValueError(f"narx: W1 must be (hidden, {n_in})")
        hidden = W1.shape[0]
        arrays = {k: np.asarray(data[k], dtype=float) for k in ("mean", "scale", "b1", "W2")}
        for k, n in (("mean", n_in), ("scale", n_in), ("b1", hidden), ("W2", hidden)):
            if arrays[k].shape != (n,):
                raise ValueError(f"narx: {k} must have {n} values")
        if any(lag < 0 for lag in x2_lags + w_lags):
            raise ValueError("narx: lags must be >= 0")
        if np.any(arrays["scale"] <= 0):
            raise ValueError("narx: scale must be positive")
        lo = hi = None
        if "lo" in data or "hi" in data:
            lo = np.asarray(data["lo"], dtype=float)
            hi = np.asarray(data["hi"], dtype=float)
            if lo.shape != (n_in,) or hi.shape != (n_in,) or np.any(lo > hi):
                raise ValueError(f"narx: lo, hi must be {n_in} values with lo <= hi")
        return cls(
            x2_lags=x2_lags,
            w_lags=w_lags,
            period_s=float(data["period_s"]),
            mean=_ro(arrays["mean"]),
            scale=_ro(arrays["scale"]),
            W1=_ro(W1),
            b1=_ro(arrays["b1"]),
            W2=_ro(arrays["W2"]),
            b2=float(data["b2"]),
            out_scale=float(data["out_scale"]),
            lo=None if lo is None else _ro(lo),
            hi=None if hi is None else _ro(hi),
            info={str(k): float(v) for k, v in dict(data.get("info", {})).items()},
        )


def _ro(a: FloatArray) -> FloatArray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


# -- training ----------------------------------------------------------------------------
def _unpack(theta: FloatArray, n_in: int, hidden: int) -> tuple[FloatArray, ...]:
    i = 0
    W1 = theta[i : i + hidden * n_in].reshape(hidden, n_in)
    i += hidden * n_in
    b1 = theta[i : i + hidden]
    i += hidden
    W2 = theta[i : i + hidden]
    i += hidden
    b2 = theta[i : i + 1]
    return W1, b1, W2, b2


def lm_problem(
    s: FloatArray, t: FloatArray, hidden: int, weight_decay: float
) -> tuple[Callable[[FloatArray], FloatArray], Callable[[FloatArray], FloatArray]]:
    """Residual and analytic Jacobian of the equation-error problem on scaled inputs ``s``
    (n_in, m) and scaled targets ``t`` (m,): ``r = [(y - t) / sqrt(m); sqrt(decay) theta]``
    with ``y = W2 . tanh(W1 s + b1) + b2``."""
    n_in, m = s.shape
    n_theta = hidden * n_in + 2 * hidden + 1
    lam = np.sqrt(weight_decay)
    sq = np.sqrt(m)  # decay measured against the mean squared error, not the sum

    def resid(theta: FloatArray) -> FloatArray:
        W1, b1, W2, b2 = _unpack(theta, n_in, hidden)
        h = np.tanh(W1 @ s + b1[:, None])
        y = W2 @ h + b2
        return np.concatenate([(y - t) / sq, lam * theta])

    def jac(theta: FloatArray) -> FloatArray:
        W1, b1, W2, _ = _unpack(theta, n_in, hidden)
        h = np.tanh(W1 @ s + b1[:, None])  # (hidden, m)
        g = (1.0 - h * h) * W2[:, None]  # d y / d (pre-activation), (hidden, m)
        J = np.empty((m + n_theta, n_theta))
        Jd = J[:m]
        Jd[:, : hidden * n_in] = (g[:, None, :] * s[None, :, :]).reshape(hidden * n_in, m).T
        Jd[:, hidden * n_in : hidden * n_in + hidden] = g.T
        Jd[:, hidden * n_in + hidden : hidden * n_in + 2 * hidden] = h.T
        Jd[:, -1] = 1.0
        Jd /= sq
        J[m:] = lam * np.eye(n_theta)
        return J

    return resid, jac


def train_lm(
    z: FloatArray,
    target: FloatArray,
    x2_lags: tuple[int, ...],
    w_lags: tuple[int, ...],
    period_s: float,
    *,
    hidden: int = 10,
    weight_decay: float = 1e-3,
    max_nfev: int = 200,
    seed: int = 0,
    init: NarxModel | None = None,
) -> NarxModel:
    """Fit the network to ``target`` (m,) [degC/s] from features ``z`` (p + q, m) by
    Levenberg-Marquardt on ``r = [y(z) - target; sqrt(weight_decay) theta] / out_scale``.

    The weight-decay rows keep the weights small (and the problem well posed: MINPACK's LM
    needs at least as many residuals as unknowns). ``init`` warm-starts from a network with
    the same lags and scaling.
    """
    n_in, m = z.shape
    lo, hi = z.min(axis=1), z.max(axis=1)
    if init is not None:
        mean, scale, out_scale = init.mean, init.scale, init.out_scale
    else:
        mean = z.mean(axis=1)
        scale = np.maximum(z.std(axis=1), 1e-6)
        out_scale = max(float(np.std(target)), 1e-9)
    s = (z - mean[:, None]) / scale[:, None]  # (n_in, m)
    t = target / out_scale
    if init is not None:
        theta0 = np.concatenate([init.W1.ravel(), init.b1, init.W2, [init.b2]])
    else:
        rng = np.random.default_rng(seed)
        theta0 = np.concatenate(
            [
                rng.normal(0.0, 1.0 / np.sqrt(n_in), hidden * n_in),
                rng.normal(0.0, 0.5, hidden),
                rng.normal(0.0, 0.1, hidden),
                [0.0],
            ]
        )
    resid, jac = lm_problem(s, t, hidden, weight_decay)
    from scipy.optimize import least_squares  # lazily: scipy is heavy to import

    res = least_squares(resid, theta0, jac=jac, method="lm", max_nfev=max_nfev)
    W1, b1, W2, b2 = _unpack(res.x, n_in, hidden)
    fit = resid(res.x)[:m] * np.sqrt(m)
    return NarxModel(
        x2_lags=tuple(x2_lags),
        w_lags=tuple(w_lags),
        period_s=period_s,
        mean=_ro(mean),
        scale=_ro(scale),
        W1=_ro(W1),
        b1=_ro(b1),
        W2=_ro(W2),
        b2=float(b2[0]),
        out_scale=out_scale,
        lo=_ro(lo),
        hi=_ro(hi),
        info={
            "train_samples": float(m),
            "train_rmse_degc_s": float(np.sqrt(np.mean((fit * out_scale) ** 2))),
            "target_rms_degc_s": float(np.sqrt(np.mean(target**2))),
            "nfev": float(res.nfev),
        },
    )
