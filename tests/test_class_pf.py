"""The class particle filters: better than the nominal EKF on x1, honest std, reproducible;
the EKF-per-particle one reduces to the project's EKF when the class is a single plant.

Kept small (few instances, few thousand particles, short records); the SPEC-sized figure
is measured with ``python -m training.class_pf``.
"""

import dataclasses

import numpy as np
import pytest
import torch

from filters.ekf import EKF, P0_DIAG
from training.class_pf import ClassEKFParticleFilter, ClassParticleFilter
from training.simulate import DEFAULT_PRIOR, sample_instances

N_INST, T, N_PART = 4, 150, 3000


@pytest.fixture(scope="module")
def data():
    d = sample_instances(N_INST, T, torch.Generator().manual_seed(21))
    return {k: v.numpy() for k, v in d.items() if torch.is_tensor(v)}


def run(filt, u, y):
    out = [filt.step(u[k], y[k]) for k in range(len(u))]
    return np.array([e.x_hat for e in out]), np.array([e.x_std for e in out])


def run_all(make, data):
    """Every instance through a fresh filter ``make(i)``: x_hat, x_std (N_INST, T, 2)."""
    est = [run(make(i), data["u"][i], data["y"][i]) for i in range(N_INST)]
    return np.stack([e[0] for e in est]), np.stack([e[1] for e in est])


def rmse(x_hat, data):
    return np.sqrt(((x_hat - data["x"]) ** 2).mean(axis=(0, 1)))


@pytest.fixture(scope="module")
def pf_estimates(data):
    return run_all(lambda i: ClassParticleFilter(N_PART, seed=i), data)


@pytest.fixture(scope="module")
def nominal_rmse(data):
    return rmse(run_all(lambda i: EKF(None), data)[0], data)


def test_beats_the_nominal_ekf_on_x1(data, pf_estimates, nominal_rmse):
    x_hat, _ = pf_estimates
    rmse_pf, rmse_n = rmse(x_hat, data), nominal_rmse
    assert rmse_pf[0] < 0.8 * rmse_n[0], (rmse_pf, rmse_n)
    assert rmse_pf[1] < np.sqrt(2.0)  # a denoiser of y at least


def test_std_is_consistent_with_the_error(data, pf_estimates):
    """Normalised errors (x_hat - x) / x_std after a short transient have RMS of order 1
    (a particle filter with few particles is somewhat overconfident, so the band is wide)."""
    x_hat, x_std = pf_estimates
    z = ((x_hat - data["x"]) / x_std)[:, 20:].reshape(-1, 2)
    rms = np.sqrt((z**2).mean(axis=0))
    assert np.all((rms > 0.5) & (rms < 2.5)), rms  # measured ~(1.6, 1.0) here
    # P2's std settles below its k = 0 value (one measurement), while X2's, driven by the
    # parameter uncertainty through the dynamics, grows from the prior's 2.9 on average.
    assert x_std[:, -1, 1].mean() < x_std[:, 0, 1].mean()
    assert x_std[:, -1, 0].mean() > x_std[:, 0, 0].mean()


def test_first_estimate_is_the_prior_mean_updated_by_y0(data):
    """At k = 0 the posterior is the prior x_s (1 + 0.2 U) weighted by N(y0; P2, 2).
    X2's prior is independent of P2 and y, so its posterior mean is x_s[0] = 25 up to the
    Monte Carlo error std(X2) / sqrt(ESS), with std(X2) = 0.2 * 25 / sqrt(3) and ESS at
    least N / 10 (the likelihood is about a quarter of P2's prior width); P2's posterior
    std is below the measurement's sqrt(2)."""
    N = 20000
    est = ClassParticleFilter(N, seed=3).step(data["u"][0, 0], data["y"][0, 0])
    assert abs(est.x_hat[0] - 25.0) < 4 * (0.2 * 25.0 / np.sqrt(3.0)) / np.sqrt(N / 10)
    assert abs(est.x_std[0] - 0.2 * 25.0 / np.sqrt(3.0)) < 0.1
    assert est.x_std[1] < np.sqrt(2.0)


def test_reset_replays_and_seeds_differ(data):
    u, y = data["u"][0, :30], data["y"][0, :30]
    pf = ClassParticleFilter(1000, seed=5)
    a, _ = run(pf, u, y)
    pf.reset()
    b, _ = run(pf, u, y)
    c, _ = run(ClassParticleFilter(1000, seed=6), u, y)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def _snapshot(pf):
    """Everything a step may change: k, the RNG state and the particle arrays (with the
    EKF filter's covariances)."""
    arrays = [pf.x, pf.p, pf.logw] + ([pf.P] if hasattr(pf, "P") else [])
    return pf.k, pf.rng.bit_generator.state, [a.copy() for a in arrays]


def _assert_unchanged(pf, before):
    after = _snapshot(pf)
    assert before[:2] == after[:2]
    for a, b in zip(before[2], after[2], strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "u, y, match",
    [
        ([1.0, 2.0, 3.0], [50.0], r"u must have shape \(2,\)"),
        ([np.nan, 2.0], [50.0], "u must be finite"),
        ([191.7, 215.9], [np.inf], "y must be finite"),
        ([191.7, 215.9], ["x"], "y must be 1 numbers"),
    ],
)
def test_bad_input_raises_and_leaves_filter_unchanged(u, y, match):
    pf = ClassParticleFilter(500, seed=1)
    pf.step([191.7, 215.9], [50.0])
    before = _snapshot(pf)
    with pytest.raises(ValueError, match=match):
        pf.step(u, y)
    _assert_unchanged(pf, before)


def test_no_particle_in_range_raises_and_leaves_filter_unchanged():
    pf = ClassParticleFilter(500, seed=1)
    pf.step([1e9, 1e9], [50.0])  # a valid but absurd input drives every particle out of range
    before = _snapshot(pf)
    with pytest.raises(FloatingPointError, match="no particle"):
        pf.step([191.7, 215.9], [50.0])
    _assert_unchanged(pf, before)


def test_ekf_pf_of_a_one_plant_class_is_that_plants_ekf(data):
    """With no parameter spread (every particle the nominal plant) and the EKF's P0, each
    particle runs the EKF of the nominal plant: the mixture equals ``EKF(None)`` (CasADi's
    automatic Jacobian there, a complex step here), estimates and std."""
    one_plant = dataclasses.replace(DEFAULT_PRIOR, param_spread=0.0)
    pf = ClassEKFParticleFilter(8, prior=one_plant, p0_diag=P0_DIAG, jitter=0.0)
    a_x, a_s = run(pf, data["u"][1], data["y"][1])
    b_x, b_s = run(EKF(None), data["u"][1], data["y"][1])
    np.testing.assert_allclose(a_x, b_x, atol=1e-9, rtol=0)
    np.testing.assert_allclose(a_s, b_s, atol=1e-9, rtol=1e-9)


def test_ekf_pf_beats_the_nominal_ekf_and_its_std_is_honest(data, nominal_rmse):
    x_hat, x_std = run_all(lambda i: ClassEKFParticleFilter(1000, seed=i), data)
    rmse_pf, rmse_n = rmse(x_hat, data), nominal_rmse
    assert rmse_pf[0] < 0.8 * rmse_n[0] and rmse_pf[1] < np.sqrt(2.0), (rmse_pf, rmse_n)
    z = ((x_hat - data["x"]) / x_std)[:, 20:].reshape(-1, 2)
    rms = np.sqrt((z**2).mean(axis=0))
    assert np.all((rms > 0.5) & (rms < 2.5)), rms
    # at k = 0 X2's posterior is its prior (y says nothing of it): mean x_s, std 0.2 x_s/sqrt 3
    np.testing.assert_allclose(x_hat[:, 0, 0], 25.0, atol=1e-9)
    np.testing.assert_allclose(x_std[:, 0, 0], 0.2 * 25.0 / np.sqrt(3.0), rtol=1e-9)


def test_ekf_pf_bad_input_raises_and_leaves_filter_unchanged():
    pf = ClassEKFParticleFilter(300, seed=2)
    pf.step([191.7, 215.9], [50.0])
    before = _snapshot(pf)
    with pytest.raises(ValueError, match="y must be finite"):
        pf.step([191.7, 215.9], [np.nan])
    _assert_unchanged(pf, before)


def test_the_bootstrap_filter_of_another_class_updates_by_its_outputs():
    """The quadruple tank at k = 0: the prior x_s (1 + 0.2 U) weighted by N(y; kc (h1, h2),
    0.0025 I). The lower levels' posterior is N(y / kc, (0.05 / kc)^2) = std 0.1 cm (the
    prior is 14 times wider, flat there); the unmeasured upper levels keep their prior mean
    x_s and std 0.2 x_s / sqrt(3), up to the Monte Carlo error of an ESS of some hundreds."""
    from training.simulate import class_prior

    prior = class_prior("quadruple_tank")
    pc = prior.cls
    y = np.array([0.5 * 12.9, 0.5 * 12.1])  # kc = 0.5; levels inside the prior's box
    N = 40000
    est = ClassParticleFilter(N, seed=5, prior=prior).step(np.array(pc.u_s), y)
    np.testing.assert_allclose(est.x_hat[:2], y / 0.5, atol=0.03)
    np.testing.assert_allclose(est.x_std[:2], 0.1, atol=0.02)
    prior_std = 0.2 * np.array(pc.x_s[2:]) / np.sqrt(3.0)
    assert np.all(np.abs(est.x_hat[2:] - np.array(pc.x_s[2:])) < 4 * prior_std / np.sqrt(100))
    np.testing.assert_allclose(est.x_std[2:], prior_std, rtol=0.15)
