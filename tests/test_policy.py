"""The bidding policies: scikit-learn equality, initial fits, windows, baselines."""

import math
import warnings

import numpy as np
import pytest

from fleet_controller.core.policy import (
    PAPER_MEAN,
    PAPER_SCALE,
    LinearSvmPolicy,
    OraclePolicy,
    ThresholdPolicy,
)


def _samples(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.column_stack(
        [rng.uniform(1000, 6000, n), rng.uniform(0.5, 5, n), rng.uniform(0, 100, n)]
    )
    return x, rng.integers(0, 2, n)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sgd_equals_scikit_learn_one_sample_at_a_time(seed: int) -> None:
    """1000 random labelled samples through partial_fit: same coef_ and intercept_."""
    from sklearn.linear_model import SGDClassifier

    x, y = _samples(seed, 1000)
    xs = (x - np.array(PAPER_MEAN)) / np.array(PAPER_SCALE)
    clf = SGDClassifier(loss="modified_huber", alpha=0.01, learning_rate="optimal")
    ours = LinearSvmPolicy(initial_fit="none")
    worst = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i in range(1000):
            clf.partial_fit(xs[i : i + 1], y[i : i + 1], classes=[0, 1])
            ours.partial_fit(x[i : i + 1], y[i : i + 1])
            worst = max(
                worst,
                float(np.abs(clf.coef_[0] - ours.coef_).max()),
                abs(float(clf.intercept_[0]) - ours.intercept_),
            )
    assert worst <= 1e-9
    assert clf.t_ == ours.t_
    np.testing.assert_allclose(
        clf.decision_function(xs), ours.decision_function(x), rtol=0, atol=1e-9
    )


def test_learn_is_partial_fit_of_one_sample() -> None:
    a, b = LinearSvmPolicy(), LinearSvmPolicy()
    a.learn(3000.0, 2.0, 60.0, True)
    b.partial_fit([[3000.0, 2.0, 60.0]], [1])
    np.testing.assert_array_equal(a.coef_, b.coef_)
    assert a.intercept_ == b.intercept_ and a.n_updates_ == 1


def test_paper_initial_fit_is_two_online_steps() -> None:
    p = LinearSvmPolicy()
    q = LinearSvmPolicy(initial_fit="none").partial_fit([[1000, 0.5, 100.0]], [1])
    q.partial_fit([[6000, 5.0, 0.0]], [0])
    np.testing.assert_array_equal(p.coef_, q.coef_)
    assert p.t_ == 3.0
    assert p.intercept_ == pytest.approx(2 * math.sqrt(10))  # eta_1 * 2
    # it learned the two points: bids for the easy one, not for the hard one
    assert p.bid(1000, 0.5, 100.0) is not None
    assert p.bid(6000, 5.0, 0.0) is None


def test_authors_initial_fit_reproduces_sklearn_1_5_fit() -> None:
    """7 epochs, t_ = 15, w = (-7.763, -7.763, 7.763), b = +-6.325 by the first shuffle."""
    signs = set()
    for seed in range(20):
        p = LinearSvmPolicy(initial_fit="authors", random_state=seed)
        assert p.t_ == 15.0
        np.testing.assert_allclose(np.abs(p.coef_), [7.763, 7.769, 7.762], atol=2e-3)
        assert abs(p.intercept_) == pytest.approx(6.3246, abs=1e-4)
        signs.add(math.copysign(1, p.intercept_))
    assert signs == {-1.0, 1.0}
    a = LinearSvmPolicy(initial_fit="authors", random_state=7)
    b = LinearSvmPolicy(initial_fit="authors", random_state=7)
    assert a.intercept_ == b.intercept_


def test_bid_value_is_distance_to_hyperplane() -> None:
    p = LinearSvmPolicy()
    d = p.bid(2000.0, 1.0, 90.0)
    assert d is not None
    f = float(p.decision_function([[2000.0, 1.0, 90.0]])[0])
    assert d.score == pytest.approx(f, rel=1e-15)
    assert d.value == pytest.approx(f / np.linalg.norm(p.coef_))


def _check_window(policy, seed: int) -> None:
    rng = np.random.default_rng(seed)
    d = rng.uniform(1000, 6000, 400)
    m = rng.uniform(0.5, 5, 400)
    lo, hi = policy.soc_window(d, m)
    for k in range(400):
        for soc in rng.uniform(0, 100, 10):
            inside = lo[k] <= soc <= hi[k]
            near = min(abs(soc - lo[k]), abs(soc - hi[k])) < 1e-7
            if not near:
                assert (policy.bid(d[k], m[k], soc) is not None) == inside


@pytest.mark.parametrize("seed", range(6))
def test_soc_window_is_exactly_where_the_policy_bids(seed: int) -> None:
    """The simulator's shortcut relies on this: bid(x) is not None iff lo <= SoC <= hi."""
    p = LinearSvmPolicy()
    x, y = _samples(seed, 30)
    p.partial_fit(x, y)  # random labels: all signs of w_soc occur across seeds
    _check_window(p, seed)
    _check_window(ThresholdPolicy(70), seed)
    _check_window(OraclePolicy(0.7), seed)


def test_window_when_soc_weight_is_zero() -> None:
    p = LinearSvmPolicy(initial_fit="none")
    p.coef_ = np.array([-1.0, 0.0, 0.0])
    lo, hi = p.soc_window(np.array([1000.0, 6000.0]), np.array([1.0, 1.0]))
    assert (lo[0], hi[0]) == (-np.inf, np.inf)
    assert lo[1] > hi[1]


def test_state_round_trip_keeps_learning_identical() -> None:
    p = LinearSvmPolicy()
    x, y = _samples(3, 20)
    p.partial_fit(x, y)
    q = LinearSvmPolicy.from_state(p.get_state())
    p.learn(4000, 3, 70, False)
    q.learn(4000, 3, 70, False)
    np.testing.assert_array_equal(p.coef_, q.coef_)
    assert p.intercept_ == q.intercept_ and p.t_ == q.t_


def test_threshold_and_oracle() -> None:
    t = ThresholdPolicy(80)
    assert t.bid(5000, 5, 79.9) is None
    assert t.bid(5000, 5, 80.0).value == 80.0
    o = OraclePolicy(1.0)
    assert o.bid(1000, 0.5, 10.0) is not None
    assert o.bid(6000, 5.0, 100.0) is not None  # 6 km at 5 kg needs 69.6 % with SoH 1
    assert OraclePolicy(0.5).bid(6000, 5.0, 100.0) is None  # ... and 139 % with SoH 0.5


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"alpha": 0}, "alpha"),
        ({"scale": (1, 0, 1)}, "scale"),
        ({"initial_fit": "x"}, "initial_fit"),
    ],
)
def test_bad_settings_are_named(kwargs: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        LinearSvmPolicy(**kwargs)
