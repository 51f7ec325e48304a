"""Universal Kriging against direct (naive) formulas of DACE / the paper."""

from __future__ import annotations

import numpy as np
import pytest

from control.kriging import FORMAT_VERSION, Kriging, KrigingInputError, regression_matrix


def samples(m: int = 40, n: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """KR210-like joint angles (deg) and a smooth 3-output error field (mm) with a trend."""
    rng = np.random.default_rng(seed)
    centre = np.array([0.0, -70.0, 90.0, 0.0, 60.0, 0.0])[:n]
    half = np.array([20.0, 18.0, 25.0, 20.0, 35.0, 40.0])[:n]
    x = centre + rng.uniform(-1, 1, (m, n)) * half
    t = np.radians(x)
    y = np.column_stack(
        [
            0.3 * np.sin(3 * t[:, 0]) + 0.01 * x[:, 1] + 0.1 * np.cos(2 * t[:, 2]),
            0.2 * np.cos(4 * t[:, 1]) * np.sin(t[:, 0]) - 0.005 * x[:, 2],
            0.15 * np.sin(2 * t[:, 2] + t[:, 1]) + 0.002 * x[:, 0] + 0.05 * np.sin(t[:, -1]),
        ]
    )
    return x, y


class Naive:
    """Textbook universal Kriging with explicit inverses and the BLUE Lagrange system."""

    def __init__(self, x: np.ndarray, y: np.ndarray, theta: np.ndarray, regression: str) -> None:
        m = x.shape[0]
        self.mx, self.sx = x.mean(0), x.std(0, ddof=1)
        self.my, self.sy = y.mean(0), y.std(0, ddof=1)
        self.xs = (x - self.mx) / self.sx
        ys = (y - self.my) / self.sy
        self.theta, self.regression = theta, regression
        self.R = self.corr(self.xs, self.xs) + np.eye(m) * (10 + m) * np.finfo(float).eps
        self.F = regression_matrix(self.xs, regression)
        ri = np.linalg.inv(self.R)
        self.beta = np.linalg.inv(self.F.T @ ri @ self.F) @ self.F.T @ ri @ ys
        res = ys - self.F @ self.beta
        self.sigma2 = np.diag(res.T @ ri @ res) / m
        sign, logdet = np.linalg.slogdet(self.R)
        assert sign > 0
        self.psi = np.exp(logdet / m) * self.sigma2.sum()
        self.ys = ys

    def corr(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = a[:, None, :] - b[None, :, :]
        return np.exp(-(d * d) @ self.theta)

    def blue(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predict and MSE from the Lagrange system [[R, F], [F^T, 0]] [w; l] = [r; f]."""
        xs = ((x - self.mx) / self.sx)[None, :]
        r = self.corr(self.xs, xs)[:, 0]
        f = regression_matrix(xs, self.regression)[0]
        m, p = self.F.shape
        kkt = np.block([[self.R, self.F], [self.F.T, np.zeros((p, p))]])
        w = np.linalg.solve(kkt, np.concatenate([r, f]))[:m]
        y = self.my + self.sy * (w @ self.ys)
        mse = self.sigma2 * self.sy**2 * (1 + w @ self.R @ w - 2 * w @ r)
        return y, mse


@pytest.mark.parametrize("regression", ["constant", "linear", "quadratic"])
def test_fixed_theta_matches_direct_formulas(regression: str) -> None:
    x, y = samples(m=45 if regression != "quadratic" else 60, n=4 if regression == "quadratic" else 6)
    n = x.shape[1]
    theta = np.linspace(0.2, 1.5, n)
    model = Kriging(regression=regression).fit(x, y, theta=theta)
    naive = Naive(x, y, theta, regression)
    np.testing.assert_allclose(model.theta, theta)
    np.testing.assert_allclose(model.beta, naive.beta, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(model.sigma2, naive.sigma2 * naive.sy**2, rtol=1e-7)
    assert model.psi == pytest.approx(naive.psi, rel=1e-8)
    probe = samples(m=5, n=n, seed=11)[0]
    for xp in probe:
        y_naive, mse_naive = naive.blue(xp)
        np.testing.assert_allclose(model.predict(xp), y_naive, rtol=0, atol=1e-8)
        np.testing.assert_allclose(model.mse(xp), mse_naive, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(model.predict(probe), np.stack([model.predict(p) for p in probe]), atol=1e-12)
    np.testing.assert_allclose(model.mse(probe)[2], model.mse(probe[2]), rtol=1e-12)


def test_standardisation_uses_sample_std_and_survives_constant_columns() -> None:
    x, y = samples(m=30)
    y = np.column_stack([y[:, 0], np.full(len(y), 2.5)])  # zero spread output -> std 1
    model = Kriging().fit(x, y, theta=0.5)
    np.testing.assert_allclose(model._x_std, x.std(0, ddof=1))
    np.testing.assert_allclose(model.predict(x[:3] + 0.1)[:, 1], 2.5, atol=1e-12)


def test_interpolates_the_samples() -> None:
    x, y = samples(m=40)
    model = Kriging().fit(x, y, theta=0.8)
    np.testing.assert_allclose(model.predict(x), y, atol=1e-7)
    assert np.all(model.mse(x) < 1e-9)


def test_analytic_gradient_matches_finite_differences() -> None:
    x, y = samples(m=35)
    model = Kriging().fit(x, y, theta=1.0)
    ys = (y - y.mean(0)) / y.std(0, ddof=1)
    rng = np.random.default_rng(4)
    for _ in range(3):
        log_theta = rng.uniform(np.log(0.05), np.log(5.0), 6)
        value, grad = model.log_psi_and_gradient(log_theta, ys)
        h = 1e-5
        fd = np.array(
            [
                (
                    model.log_psi_and_gradient(log_theta + h * e, ys)[0]
                    - model.log_psi_and_gradient(log_theta - h * e, ys)[0]
                )
                / (2 * h)
                for e in np.eye(6)
            ]
        )
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-8)
        naive = Naive(x, y, np.exp(log_theta), "linear")
        assert value == pytest.approx(np.log(naive.psi), abs=1e-9)


def test_maximum_likelihood_is_a_local_minimum_and_deterministic() -> None:
    x, y = samples(m=60)
    model = Kriging(n_starts=4, seed=7).fit(x, y)
    again = Kriging(n_starts=4, seed=7).fit(x, y)
    np.testing.assert_array_equal(model.theta, again.theta)
    lo, hi = model.theta_bounds
    for k in range(6):
        for factor in (0.9, 1.1):
            theta = model.theta.copy()
            theta[k] = np.clip(theta[k] * factor, lo, hi)
            assert Kriging().fit(x, y, theta=theta).psi >= model.psi * (1 - 1e-9)
    # And better than theta0 itself.
    assert model.psi < Kriging().fit(x, y, theta=0.1).psi


def test_one_theta_per_output() -> None:
    x, y = samples(m=60)
    shared = Kriging(n_starts=3).fit(x, y)
    separate = Kriging(shared_theta=False, n_starts=3).fit(x, y)
    assert separate.theta.shape == (3, 6) and separate.psi.shape == (3,)
    at_shared = Kriging(shared_theta=False).fit(x, y, theta=np.tile(shared.theta, (3, 1)))
    assert np.all(separate.psi <= at_shared.psi * (1 + 1e-9))
    for k in range(3):
        single = Kriging().fit(x, y[:, k], theta=separate.theta[k])
        assert single.psi == pytest.approx(separate.psi[k], rel=1e-12)
        np.testing.assert_allclose(single.predict(x[:4] + 0.5)[:, 0], separate.predict(x[:4] + 0.5)[:, k], atol=1e-12)
    # single-pose fast path agrees with the batch path
    np.testing.assert_allclose(separate.predict(x[5] + 0.3), separate.predict((x[5] + 0.3)[None, :])[0], atol=1e-12)


def test_refuses_inputs_that_break_the_fit() -> None:
    x, y = samples(m=20)
    bad = x.copy()
    bad[3, 2] = np.nan
    with pytest.raises(KrigingInputError, match=r"X\[3, 2\] is nan"):
        Kriging().fit(bad, y)
    bad_y = y.copy()
    bad_y[7, 1] = np.inf
    with pytest.raises(KrigingInputError, match=r"Y\[7, 1\] is inf"):
        Kriging().fit(x, bad_y)
    dup = x.copy()
    dup[12] = dup[4]
    with pytest.raises(KrigingInputError, match="rows 4 and 12 are the same site"):
        Kriging().fit(dup, y)
    with pytest.raises(KrigingInputError, match="6 samples is fewer than the 7 terms"):
        Kriging().fit(x[:6], y[:6], theta=1.0)
    with pytest.raises(KrigingInputError, match="28 terms"):
        Kriging(regression="quadratic").fit(x, y, theta=1.0)
    with pytest.raises(KrigingInputError, match="19 rows"):
        Kriging().fit(x[:19], y)
    with pytest.raises(KrigingInputError, match="theta must be"):
        Kriging().fit(x, y, theta=[1.0, 2.0])
    with pytest.raises(RuntimeError, match="not fitted"):
        Kriging().predict(x[0])


def test_save_load_round_trip_and_refusals(tmp_path) -> None:
    x, y = samples(m=40)
    model = Kriging(shared_theta=False, n_starts=2).fit(x, y)
    path = tmp_path / "model.npz"
    model.save(path)
    loaded = Kriging.load(path)
    probe = samples(m=6, seed=5)[0]
    np.testing.assert_array_equal(loaded.theta, model.theta)
    np.testing.assert_allclose(loaded.predict(probe), model.predict(probe), rtol=0, atol=1e-13)
    assert loaded.shared_theta is False and loaded.regression == "linear"

    with np.load(path) as data:
        fields = dict(data)
    fields["psi"] = fields["psi"] * 1.01
    np.savez(tmp_path / "corrupt.npz", **fields)
    with pytest.raises(ValueError, match="does not match the refit"):
        Kriging.load(tmp_path / "corrupt.npz")
    fields["format_version"] = np.array(FORMAT_VERSION + 1)
    np.savez(tmp_path / "future.npz", **fields)
    with pytest.raises(ValueError, match="format_version 2 is not supported"):
        Kriging.load(tmp_path / "future.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match="not a hilgw-kriging file"):
        Kriging.load(tmp_path / "other.npz")


def test_agrees_with_smt_at_equal_theta() -> None:
    smt = pytest.importorskip("smt.surrogate_models")
    x, y = samples(m=30, n=3)
    smt_model = smt.KRG(
        poly="linear",
        corr="squar_exp",
        theta0=[0.5] * 3,
        n_start=2,
        print_global=False,
        nugget=(10 + 30) * np.finfo(float).eps,
    )
    smt_model.set_training_values(x, y[:, 0])
    smt_model.train()
    theta = np.asarray(smt_model.optimal_theta)
    ours = Kriging().fit(x, y[:, 0], theta=theta)
    probe = samples(m=10, n=3, seed=9)[0]
    np.testing.assert_allclose(ours.predict(probe)[:, 0], smt_model.predict_values(probe)[:, 0], atol=1e-8)
    psi_smt = 10 ** (-float(smt_model.optimal_rlf_value) / 30)
    assert ours.psi == pytest.approx(psi_smt, rel=1e-6)


# ---------------------------------------------------------------- optimiser internals (issue 5)
from control.kriging import SEARCH_DEFAULT, SEARCH_EXHAUSTIVE  # noqa: E402
from control.kriging_likelihood import ConcentratedLikelihood, inverse_from_cholesky  # noqa: E402


def noisy_samples(m: int = 80, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The smooth field plus noise of about a third of its spread (psi is multimodal)."""
    x, y = samples(m=m, seed=seed)
    return x, y + np.random.default_rng(seed + 100).normal(0.0, 0.3 * y.std(axis=0), y.shape)


@pytest.mark.parametrize("m", [40, 64, 65, 131, 200])
def test_inverse_from_cholesky_is_the_inverse(m: int) -> None:
    # sizes below, at and above the recursion leaf (64), odd splits included
    rng = np.random.default_rng(m)
    a = rng.normal(size=(m, m))
    r = a @ a.T / m + np.eye(m)
    chol = np.linalg.cholesky(r)
    stale = np.asfortranarray(chol + np.triu(rng.normal(size=(m, m)), 1))  # upper part must not be read
    r_inv = inverse_from_cholesky(stale)
    np.testing.assert_allclose(
        np.tril(r_inv), np.tril(np.linalg.inv(r)), rtol=0, atol=1e-11 * np.abs(np.linalg.inv(r)).max()
    )


@pytest.mark.slow
def test_likelihood_matches_the_reference_fit_for_one_and_several_outputs() -> None:
    x, y = samples(m=50)
    model = Kriging(shared_theta=False).fit(x, y, theta=0.7)
    likelihood = ConcentratedLikelihood(model._xs, model._f, model._nugget)
    ys = (y - y.mean(0)) / y.std(0, ddof=1)
    log_theta = np.log(np.linspace(0.3, 2.0, 6))
    naive_all = Naive(x, y, np.exp(log_theta), "linear")
    value, _ = likelihood.log_psi_and_gradient(log_theta, ys)
    assert value == pytest.approx(np.log(naive_all.psi), abs=1e-10)
    log_det_root, sigma2 = likelihood.log_det_and_sigma2(log_theta, ys)
    np.testing.assert_allclose(sigma2, naive_all.sigma2, rtol=1e-9)
    for k in range(3):
        single = Naive(x, y[:, k : k + 1], np.exp(log_theta), "linear")
        assert log_det_root + np.log(sigma2[k]) == pytest.approx(np.log(single.psi), abs=1e-10)
        assert likelihood.log_psi_and_gradient(log_theta, ys[:, k : k + 1])[0] == pytest.approx(
            np.log(single.psi), abs=1e-10
        )
    # extreme theta: accepted or refused exactly as the reference fit does, same value
    for theta in (1e-9, 1e-6, 1e3):
        reference = model._fit_at(np.full(6, theta), ys, np.arange(3))
        found = likelihood.log_psi_and_gradient(np.full(6, np.log(theta)), ys)
        assert (found is None) == (reference is None)
        if reference is not None:
            assert found[0] == pytest.approx(np.log(reference.psi), abs=1e-9)
    # a constant input makes the linear trend rank deficient (rcond(G) = 0): refused
    x_flat = x.copy()
    x_flat[:, 2] = 5.0
    xs_flat = (x_flat - x_flat.mean(0)) / np.where(x_flat.std(0, ddof=1) > 0, x_flat.std(0, ddof=1), 1.0)
    refusing = ConcentratedLikelihood(xs_flat, regression_matrix(xs_flat, "linear"), model._nugget)
    assert refusing.log_psi_and_gradient(log_theta, ys) is None
    assert refusing.log_det_and_sigma2(log_theta, ys) is None


def test_screening_one_cholesky_scores_every_output() -> None:
    x, y = samples(m=40)
    model = Kriging(shared_theta=False, n_screen=12).fit(x, y, theta=1.0)
    ys = (y - y.mean(0)) / y.std(0, ddof=1)
    lo, hi = np.log(model.theta_bounds)
    before = model._likelihood.n_evaluations
    unit, values = model._screen(ys, [np.array([k]) for k in range(3)], 6, lo, hi)
    assert model._likelihood.n_evaluations - before == 12  # not 3 x 12
    for c in (0, 5, 11):
        theta = np.exp(lo + (hi - lo) * unit[c])
        for k in range(3):
            assert values[c, k] == pytest.approx(np.log(Kriging().fit(x, y[:, k], theta=theta).psi), abs=1e-9)


@pytest.mark.slow
def test_search_stops_when_it_joins_a_searched_basin() -> None:
    x, y = noisy_samples(m=60)
    model = Kriging().fit(x, y[:, 0], theta=1.0)
    ys = ((y - y.mean(0)) / y.std(0, ddof=1))[:, :1]
    bounds = [tuple(np.log(model.theta_bounds))] * 6
    end_value, end_x, joined = model._local_search(np.full(6, np.log(0.1)), ys, bounds, 1e-7, 1e-6)
    assert not joined
    start = end_x + 0.8 * np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]) / np.sqrt(6)
    n0 = model._likelihood.n_evaluations
    free_value, free_x, _ = model._local_search(start, ys, bounds, 1e-7, 1e-6)
    n_free = model._likelihood.n_evaluations - n0
    assert np.linalg.norm(free_x - end_x) < 0.05  # same basin
    n0 = model._likelihood.n_evaluations
    value, x_stop, joined = model._local_search(start, ys, bounds, 1e-7, 1e-6, basins=[(end_value, end_x)])
    assert joined and model._likelihood.n_evaluations - n0 < n_free
    assert np.linalg.norm(x_stop - end_x) < SEARCH_DEFAULT.join_radius and value >= end_value


@pytest.mark.slow
@pytest.mark.parametrize("shared", [False, True])
def test_default_search_is_no_worse_than_the_exhaustive_one_with_fewer_evaluations(shared: bool) -> None:
    x, y = noisy_samples(m=80)
    fast = Kriging(shared_theta=shared, n_starts=6, n_screen=40).fit(x, y)
    exhaustive = Kriging(shared_theta=shared, n_starts=6, n_screen=40)
    exhaustive.search = SEARCH_EXHAUSTIVE
    exhaustive.fit(x, y)
    assert np.all(np.atleast_1d(fast.psi) <= np.atleast_1d(exhaustive.psi) * (1 + 1e-9))
    assert fast.n_evaluations < exhaustive.n_evaluations
