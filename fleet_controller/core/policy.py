"""Bidding policies (Sec. 3.2 and 5.3-5.4 of the paper).

Every policy answers one question for a task ``(distance_m, mass_kg)`` at the UAV's current
``soc_percent``: bid or not, and with what value. The learning policy is the paper's linear
SVM trained online by SGD; the others are the threshold baseline and a ground-truth oracle.

Each policy also states, in closed form, the set of SoC values at which it would bid
(:meth:`soc_window`). The fast simulator uses that to jump to the moment charging makes a
UAV bid instead of ticking through idle seconds; the runtime only ever calls :meth:`bid`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

import energy
from fleet_controller.core.errors import ConfigError

__all__ = [
    "PAPER_MEAN",
    "PAPER_SCALE",
    "SOC_WINDOW_EPS",
    "BidDecision",
    "BiddingPolicy",
    "LinearSvmPolicy",
    "OraclePolicy",
    "ThresholdPolicy",
    "soc_window_times",
]

#: Standardisation of ``[distance_m, mass_kg, soc_percent]`` given in Sec. 5.
PAPER_MEAN: tuple[float, float, float] = (3500.0, 2.75, 50.0)
PAPER_SCALE: tuple[float, float, float] = (1443.38, 1.298, 28.87)

InitialFit = Literal["paper", "authors", "none"]

#: How far (in % SoC) a bid window is widened before it is mapped to time by
#: :func:`soc_window_times`: rounding can then only make a start early, never late.
SOC_WINDOW_EPS: float = 1e-9


def soc_window_times(
    lo: ArrayLike,
    hi: ArrayLike,
    soc_percent: ArrayLike,
    t_s: ArrayLike,
    tau_s: float,
    *,
    eps: float = SOC_WINDOW_EPS,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """When a UAV charging from ``soc_percent`` at ``t_s`` is inside the SoC window
    ``[lo, hi]`` (:meth:`BiddingPolicy.soc_window`): ``(ta, tb)`` in sim s.

    Charging follows the paper's curve, ``SoC(t) = 100 - (100 - soc) exp(-(t - t_s) /
    tau_s)`` (``tau_s``: :attr:`energy.EnergyParams.charge_time_constant_s`). ``ta`` is
    ``-inf`` when the UAV is above ``lo`` already, ``+inf`` when it never gets there
    (``lo >= 100``); ``tb`` is ``-inf`` when it is above ``hi`` already, ``+inf`` when it
    never leaves (``hi >= 100``). The window is widened by ``eps`` first. Element-wise over
    arrays (one row per UAV or per task); the fast simulator's arithmetic, in its order.
    """
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    s0 = np.asarray(soc_percent, dtype=float)
    head = 100.0 - s0
    lo_w, hi_w = lo - eps, hi + eps
    with np.errstate(divide="ignore", invalid="ignore"):
        a_t = t_s + tau_s * np.log(head / (100.0 - lo_w))
        b_t = t_s + tau_s * np.log(head / (100.0 - hi_w))
    ta = np.where(lo_w <= s0, -np.inf, np.where(lo >= 100.0, np.inf, a_t))
    tb = np.where(hi_w < s0, -np.inf, np.where(hi_w >= 100.0, np.inf, b_t))
    return ta, tb


@dataclass(frozen=True, slots=True)
class BidDecision:
    """What a policy says about one task: a bid with ``value`` (``None`` means no bid)."""

    value: float
    #: ``f(x)``, the signed decision-function score behind the bid.
    score: float


class BiddingPolicy(Protocol):
    """What the UAV controller needs from a policy."""

    def bid(
        self, distance_m: float, mass_kg: float, soc_percent: float
    ) -> BidDecision | None:  # pragma: no cover - protocol
        """A bid for the task at this SoC, or ``None``."""
        ...

    def learn(
        self, distance_m: float, mass_kg: float, soc_takeoff_percent: float, delivered: bool
    ) -> None:  # pragma: no cover - protocol
        """Learn from one finished attempt."""
        ...

    def soc_window(
        self, distance_m: NDArray[np.float64], mass_kg: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:  # pragma: no cover - protocol
        """``(lo, hi)``: the policy bids iff ``lo <= soc_percent <= hi`` (per task)."""
        ...

    def decide_many(
        self, x: NDArray[np.float64]
    ) -> NDArray[np.bool_]:  # pragma: no cover - protocol
        """Vectorised bid decisions for rows ``[distance_m, mass_kg, soc_percent]``."""
        ...


# --------------------------------------------------------------------------- learning policy


def _dloss_modified_huber(p: float, y: float) -> float:
    """Derivative of the modified Huber loss w.r.t. the prediction ``p`` (y in {-1, +1})."""
    z = p * y
    if z >= 1.0:
        return 0.0
    if z >= -1.0:
        return -2.0 * y * (1.0 - z)
    return -4.0 * y


def _loss_modified_huber(p: float, y: float) -> float:
    z = p * y
    if z >= 1.0:
        return 0.0
    if z >= -1.0:
        return (1.0 - z) * (1.0 - z)
    return -4.0 * z


class LinearSvmPolicy:
    """The paper's bidding policy: ``f(x) = w . x~ + b`` learned online by SGD.

    Bid iff ``f(x) >= 0``; the bid value is the distance to the hyperplane ``f(x) / ||w||``.
    Training is plain SGD on the modified Huber loss with an L2 penalty and the "optimal"
    learning-rate schedule of Bottou, ``eta_t = 1 / (alpha (t0 + t - 1))``: step for step the
    same arithmetic as scikit-learn's ``SGDClassifier(loss="modified_huber", alpha=alpha,
    learning_rate="optimal").partial_fit`` (a test asserts equal ``coef_`` and
    ``intercept_`` to 1e-9 over 1000 samples), in a few float operations instead of a
    Cython call.

    Parameters
    ----------
    alpha : float, default 0.01
        L2 regularisation strength (> 0). The paper also sets eta0 = 0.01, which the
        "optimal" schedule does not use.
    mean, scale : sequence of 3 floats
        Fixed standardisation ``x~ = (x - mean) / scale`` of ``[d, m, SoC]``; default the
        paper's ``mu = (3500, 2.75, 50)``, ``sigma = (1443.38, 1.298, 28.87)``.
    initial_fit : {"paper", "authors", "none"}, default "paper"
        How the two assumed points ``([d_min, m_min, 100], 1)`` and
        ``([d_max, m_max, 0], 0)`` are learned:

        - ``"paper"``: one SGD step on each, in the order the paper lists them: the same
          online update as every later sample, identical for every UAV.
        - ``"authors"``: what the authors' ``SGDClassifier.fit()`` (scikit-learn 1.5.2) does:
          epochs over both points in a shuffled order until the training loss stops
          improving (tol 1e-3, 5 epochs without change). The first shuffle decides the sign
          of the intercept (+-6.325), so about half of a fleet starts optimistic and half
          pessimistic. The shuffle is drawn from ``random_state``.
        - ``"none"``: start from ``w = 0, b = 0`` (for tests).
    task_bounds : (d_min, d_max, m_min, m_max)
        Where the two assumed points lie; default Table 1.
    random_state : numpy Generator, int or None
        Only used by ``initial_fit="authors"``.

    Attributes
    ----------
    coef_ : ndarray of shape (3,)
        ``w`` on the standardised features.
    intercept_ : float
        ``b``.
    t_ : float
        SGD step counter, as scikit-learn's ``t_`` (1 + number of steps taken).
    n_updates_ : int
        Number of online updates after the initial fit.
    """

    __slots__ = (
        "_coef",
        "_mu",
        "_norm",
        "_sigma",
        "_t0",
        "_w",
        "alpha",
        "initial_fit",
        "intercept_",
        "n_updates_",
        "t_",
        "task_bounds",
    )
    _coef: NDArray[np.float64] | None  # None: not built since the last update (coef_)

    def __init__(
        self,
        *,
        alpha: float = 0.01,
        mean: Sequence[float] = PAPER_MEAN,
        scale: Sequence[float] = PAPER_SCALE,
        initial_fit: InitialFit = "paper",
        task_bounds: tuple[float, float, float, float] = (1000.0, 6000.0, 0.5, 5.0),
        random_state: np.random.Generator | int | None = None,
    ) -> None:
        if not (isinstance(alpha, int | float) and math.isfinite(alpha) and alpha > 0):
            raise ConfigError(f"alpha must be a finite number > 0, got {alpha!r}")
        if len(mean) != 3 or len(scale) != 3:
            raise ConfigError(f"mean and scale need 3 values each, got {mean!r} and {scale!r}")
        if any(not (s > 0) for s in scale):
            raise ConfigError(f"scale values must be > 0, got {scale!r}")
        if initial_fit not in ("paper", "authors", "none"):
            raise ConfigError(
                f"initial_fit must be 'paper', 'authors' or 'none', got {initial_fit!r}"
            )
        self.alpha = float(alpha)
        self._mu = tuple(float(v) for v in mean)
        self._sigma = tuple(float(v) for v in scale)
        self.initial_fit = initial_fit
        self.task_bounds = task_bounds
        # Bottou's heuristic for t0, exactly as scikit-learn computes it.
        typw = math.sqrt(1.0 / math.sqrt(self.alpha))
        initial_eta0 = typw / max(1.0, _dloss_modified_huber(-typw, 1.0))
        self._t0 = 1.0 / (initial_eta0 * self.alpha)
        self._set_coef(np.zeros(3))
        self.intercept_ = 0.0
        self.t_ = 1.0
        self.n_updates_ = 0
        d_min, d_max, m_min, m_max = task_bounds
        points = [((d_min, m_min, 100.0), 1), ((d_max, m_max, 0.0), 0)]
        if initial_fit == "paper":
            for x, y in points:  # one call each, as two partial_fit calls would do
                self._sgd_steps([(self._scale(x), 1.0 if y else -1.0)])
        elif initial_fit == "authors":
            self._fit_epochs(points, np.random.default_rng(random_state))

    def __repr__(self) -> str:
        w = ", ".join(f"{v:.4g}" for v in self.coef_)
        return f"LinearSvmPolicy(coef_=[{w}], intercept_={self.intercept_:.4g}, t_={self.t_:g})"

    # -- learning ----------------------------------------------------------------------

    @property
    def coef_(self) -> NDArray[np.float64]:
        """``w`` on the standardised features (shape (3,))."""
        coef = self._coef
        if coef is None:  # built when first asked for after an update (see _set_w)
            coef = self._coef = np.array(self._w)
        return coef

    @property
    def weights(self) -> tuple[float, float, float]:
        """``w`` as three Python floats: :attr:`coef_`'s values, as :meth:`bid` uses them."""
        return self._w

    @coef_.setter
    def coef_(self, value: ArrayLike) -> None:
        self._set_coef(np.asarray(value, dtype=float).reshape(3))

    def _set_coef(self, coef: NDArray[np.float64]) -> None:
        # w as Python floats and ||w||, cached: decisions are made far more often than updates
        self._coef = coef
        w0, w1, w2 = (float(v) for v in coef)
        self._w = (w0, w1, w2)
        n = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        self._norm = n if n > 0 else 1.0

    def _set_w(self, w0: float, w1: float, w2: float) -> None:
        """:meth:`_set_coef` from three floats (``coef_`` is built when next asked for: a
        UAV learns once a flight, and deciding needs only the floats)."""
        self._coef = None
        self._w = (w0, w1, w2)
        n = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        self._norm = n if n > 0 else 1.0

    def _scale(self, x: Sequence[float]) -> tuple[float, float, float]:
        mu, sg = self._mu, self._sigma
        return ((x[0] - mu[0]) / sg[0], (x[1] - mu[1]) / sg[1], (x[2] - mu[2]) / sg[2])

    def _sgd_steps(self, samples: Sequence[tuple[tuple[float, float, float], float]]) -> float:
        """SGD steps over ``samples`` (scaled x, y in {-1, +1}) in order; returns summed loss.

        The arithmetic is scikit-learn's ``_plain_sgd`` with its ``WeightVector``: ``w`` is
        held as ``w_data * wscale`` during one call, the L2 shrink multiplies ``wscale`` and
        the gradient step adds ``update / wscale`` to ``w_data``; ``wscale`` is folded back
        into ``w`` when it falls below 1e-9 and at the end of the call. Keeping that order
        makes the result equal to scikit-learn's to the last few bits, not just in exact
        arithmetic.
        """
        w0, w1, w2 = self._w
        wscale = 1.0
        b = self.intercept_
        alpha, t0, t = self.alpha, self._t0, self.t_
        sumloss = 0.0
        for (x0, x1, x2), y in samples:
            p = (w0 * x0 + w1 * x1 + w2 * x2) * wscale + b
            eta = 1.0 / (alpha * (t0 + t - 1.0))
            sumloss += _loss_modified_huber(p, y)
            update = -eta * _dloss_modified_huber(p, y)
            wscale *= max(0.0, 1.0 - eta * alpha)
            if wscale < 1e-9:
                w0, w1, w2 = w0 * wscale, w1 * wscale, w2 * wscale
                wscale = 1.0
            if update != 0.0:
                c = update / wscale
                w0 += x0 * c
                w1 += x1 * c
                w2 += x2 * c
                b += update
            t += 1.0
        self._set_w(w0 * wscale, w1 * wscale, w2 * wscale)
        self.intercept_ = b
        self.t_ = t
        return sumloss

    def _fit_epochs(
        self,
        points: list[tuple[tuple[float, float, float], int]],
        rng: np.random.Generator,
        *,
        max_iter: int = 1000,
        tol: float = 1e-3,
        n_iter_no_change: int = 5,
    ) -> None:
        """scikit-learn ``fit()`` semantics (1.5.x): shuffled epochs, stop on no improvement."""
        xs = [(self._scale(x), 1.0 if y else -1.0) for x, y in points]
        best = math.inf
        no_improvement = 0
        for _ in range(max_iter):
            sumloss = self._sgd_steps([xs[k] for k in rng.permutation(len(xs))])
            if sumloss > best - tol * len(xs):
                no_improvement += 1
            else:
                no_improvement = 0
            best = min(best, sumloss)
            if no_improvement >= n_iter_no_change:
                break

    def partial_fit(self, X: ArrayLike, y: ArrayLike) -> LinearSvmPolicy:
        """One SGD pass over the rows of ``X`` (``[d, m, SoC]``, raw units) in order.

        ``y`` holds labels in {0, 1} (1 = delivered). Returns ``self``. Unlike
        scikit-learn's default (``shuffle=True``) the rows are not shuffled; with one row per
        call, as the UAVs learn, the two are the same.
        """
        xa = np.atleast_2d(np.asarray(X, dtype=float))
        ya = np.atleast_1d(np.asarray(y))
        if xa.shape[1] != 3 or xa.shape[0] != ya.shape[0]:
            raise ValueError(f"X must have shape (n, 3) matching y, got {xa.shape} and {ya.shape}")
        bad = [v for v in ya.tolist() if v not in (0, 1)]
        if bad:
            raise ValueError(f"labels must be 0 or 1, got {bad[0]!r}")
        self._sgd_steps(
            [(self._scale(row), 1.0 if lab else -1.0) for row, lab in zip(xa, ya, strict=True)]
        )
        return self

    def learn(
        self, distance_m: float, mass_kg: float, soc_takeoff_percent: float, delivered: bool
    ) -> None:
        """Learn from one attempt: ``([d, m, SoC_takeoff], delivered)``."""
        xs = self._scale((distance_m, mass_kg, soc_takeoff_percent))
        self._sgd_steps([(xs, 1.0 if delivered else -1.0)])
        self.n_updates_ += 1

    # -- deciding ------------------------------------------------------------------------

    def decision_function(self, X: ArrayLike) -> NDArray[np.float64]:
        """``f(x) = w . x~ + b`` for rows ``[distance_m, mass_kg, soc_percent]``."""
        xa = np.atleast_2d(np.asarray(X, dtype=float))
        xs = (xa - np.asarray(self._mu)) / np.asarray(self._sigma)
        w = self.coef_
        return xs[:, 0] * w[0] + xs[:, 1] * w[1] + xs[:, 2] * w[2] + self.intercept_

    def decide_many(self, x: NDArray[np.float64]) -> NDArray[np.bool_]:
        """``f(x) >= 0`` for each row."""
        return self.decision_function(x) >= 0.0

    def score(self, distance_m: float, mass_kg: float, soc_percent: float) -> float:
        """``f(x)`` for one task (same arithmetic as :meth:`decision_function`)."""
        mu, sg, w = self._mu, self._sigma, self._w
        return (
            (distance_m - mu[0]) / sg[0] * w[0]
            + (mass_kg - mu[1]) / sg[1] * w[1]
            + (soc_percent - mu[2]) / sg[2] * w[2]
            + self.intercept_
        )

    @property
    def weight_norm(self) -> float:
        """``||w||_2`` (the intercept excluded); 1 if ``w = 0`` so bid values stay finite."""
        return self._norm

    def bid(self, distance_m: float, mass_kg: float, soc_percent: float) -> BidDecision | None:
        """Bid ``f(x) / ||w||`` iff ``f(x) >= 0``."""
        mu, sg, w = self._mu, self._sigma, self._w
        f = (  # score(), inline: the simulator asks for tens of thousands of bids a trial
            (distance_m - mu[0]) / sg[0] * w[0]
            + (mass_kg - mu[1]) / sg[1] * w[1]
            + (soc_percent - mu[2]) / sg[2] * w[2]
            + self.intercept_
        )
        if f < 0.0:
            return None
        return BidDecision(value=f / self._norm, score=f)

    def soc_window(
        self, distance_m: NDArray[np.float64], mass_kg: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """SoC interval where ``f >= 0``: ``[s*, inf)`` if ``w_soc > 0``, ``(-inf, s*]`` if < 0."""
        mu, sg, w = self._mu, self._sigma, self.coef_
        a = (
            (np.asarray(distance_m) - mu[0]) / sg[0] * w[0]
            + (np.asarray(mass_kg) - mu[1]) / sg[1] * w[1]
            + self.intercept_
        )
        if w[2] > 0:
            return mu[2] - a * sg[2] / w[2], np.full_like(a, np.inf)
        if w[2] < 0:
            return np.full_like(a, -np.inf), mu[2] - a * sg[2] / w[2]
        always = a >= 0
        return np.where(always, -np.inf, np.inf), np.where(always, np.inf, -np.inf)

    @property
    def scaler(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The feature standardisation ``(mean, scale)`` of ``[distance, mass, SoC]``."""
        return self._mu, self._sigma  # type: ignore[return-value]

    def required_soc(self, distance_m: float, mass_kg: float) -> float | None:
        """The SoC ``s*`` with ``f(d, m, s*) = 0`` when ``f`` rises with SoC, else ``None``."""
        mu, sg, w = self._mu, self._sigma, self._w
        if not w[2] > 0:
            return None
        # soc_window's arithmetic, on one task
        a = (distance_m - mu[0]) / sg[0] * w[0] + (mass_kg - mu[1]) / sg[1] * w[1] + self.intercept_
        return float(mu[2] - a * sg[2] / w[2])

    # -- persistence -------------------------------------------------------------------------

    def get_state(self) -> dict[str, object]:
        """A JSON-able snapshot of the learned state (and the settings needed to rebuild it)."""
        return {
            "kind": "linear-svm",
            "alpha": self.alpha,
            "mean": list(self._mu),
            "scale": list(self._sigma),
            "coef": [float(v) for v in self.coef_],
            "intercept": float(self.intercept_),
            "t": float(self.t_),
            "n_updates": int(self.n_updates_),
        }

    @classmethod
    def from_state(cls, state: dict[str, object]) -> LinearSvmPolicy:
        """Rebuild a policy saved with :meth:`get_state` (learning resumes where it stopped)."""
        if state.get("kind") != "linear-svm":
            raise ConfigError(f"not a linear-svm policy state: kind={state.get('kind')!r}")
        p = cls(
            alpha=float(state["alpha"]),  # type: ignore[arg-type]
            mean=state["mean"],  # type: ignore[arg-type]
            scale=state["scale"],  # type: ignore[arg-type]
            initial_fit="none",
        )
        coef = np.asarray(state["coef"], dtype=float)
        if coef.shape != (3,) or not np.all(np.isfinite(coef)):
            raise ConfigError(f"policy coef must be 3 finite numbers, got {state['coef']!r}")
        p._set_coef(coef)
        p.intercept_ = float(state["intercept"])  # type: ignore[arg-type]
        p.t_ = float(state["t"])  # type: ignore[arg-type]
        p.n_updates_ = int(state.get("n_updates", 0))  # type: ignore[call-overload]
        return p


# --------------------------------------------------------------------------- baselines


class ThresholdPolicy:
    """Baseline of Sec. 5.3: bid iff ``SoC >= threshold``; the bid value is the SoC."""

    __slots__ = ("threshold_percent",)

    def __init__(self, threshold_percent: float) -> None:
        if not (0.0 <= threshold_percent <= 100.0):
            raise ConfigError(f"threshold must be in [0, 100], got {threshold_percent!r}")
        self.threshold_percent = float(threshold_percent)

    def __repr__(self) -> str:
        return f"ThresholdPolicy({self.threshold_percent:g})"

    def bid(self, distance_m: float, mass_kg: float, soc_percent: float) -> BidDecision | None:
        """Bid the SoC iff it reaches the threshold."""
        if soc_percent >= self.threshold_percent:
            return BidDecision(value=soc_percent, score=soc_percent - self.threshold_percent)
        return None

    def learn(
        self, distance_m: float, mass_kg: float, soc_takeoff_percent: float, delivered: bool
    ) -> None:
        """The baseline does not learn."""

    def soc_window(
        self, distance_m: NDArray[np.float64], mass_kg: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``[threshold, inf)`` for every task."""
        shape = np.shape(distance_m)
        return np.full(shape, self.threshold_percent), np.full(shape, np.inf)

    def decide_many(self, x: NDArray[np.float64]) -> NDArray[np.bool_]:
        """``SoC >= threshold`` for each row."""
        return np.asarray(x)[:, 2] >= self.threshold_percent


class OraclePolicy:
    """Upper reference (not in the paper): bids from the ground truth of its own battery.

    It knows its true SoH and the energy model, bids iff the delivery would succeed, and its
    bid value is the spare SoC at the destination above the abort threshold, so under the
    least-confident rule the UAV that is *just* capable wins.
    """

    __slots__ = ("delivery_radius_m", "params", "soh", "xi")

    def __init__(
        self,
        soh: float,
        *,
        xi: float = 0.5,
        delivery_radius_m: float = 0.0,
        params: energy.EnergyParams = energy.DEFAULT_PARAMS,
    ) -> None:
        self.soh = float(soh)
        self.xi = float(xi)
        self.delivery_radius_m = float(delivery_radius_m)
        self.params = params

    def __repr__(self) -> str:
        return f"OraclePolicy(soh={self.soh:.3f})"

    def _need(self, distance_m: ArrayLike, mass_kg: ArrayLike) -> NDArray[np.float64]:
        return np.asarray(
            energy.min_takeoff_soc(
                distance_m,
                mass_kg,
                self.soh,
                xi=self.xi,
                delivery_radius_m=self.delivery_radius_m,
                params=self.params,
            )
        )

    def bid(self, distance_m: float, mass_kg: float, soc_percent: float) -> BidDecision | None:
        """Bid iff the true energy model says the delivery succeeds."""
        need = float(self._need(distance_m, mass_kg))
        if soc_percent > 0 and soc_percent >= need:
            spare = (soc_percent - need) * (1.0 - self.xi)
            return BidDecision(value=spare, score=spare)
        return None

    def learn(
        self, distance_m: float, mass_kg: float, soc_takeoff_percent: float, delivered: bool
    ) -> None:
        """The oracle has nothing to learn."""

    def soc_window(
        self, distance_m: NDArray[np.float64], mass_kg: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``[SoC needed, inf)`` per task."""
        need = self._need(distance_m, mass_kg)
        return np.maximum(need, np.nextafter(0.0, 1.0)), np.full_like(need, np.inf)

    def decide_many(self, x: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Ground-truth decisions for each row."""
        x = np.asarray(x)
        return (x[:, 2] > 0) & (x[:, 2] >= self._need(x[:, 0], x[:, 1]))
