"""The instance sampler and the batched simulator against SPEC 1, with statistical bounds.

Every statistical test is seeded; the bounds are two-sided at alpha = 1e-4 (normal or
chi-square), so a correct sampler fails them with probability ~1e-4 per seed.
"""

import numpy as np
import pytest
import torch
from scipy import stats

from plants import evaporator as plant
from training import simulate as sim

NOMINAL = np.array(plant.NOMINAL)
X_S, U_S = np.array(plant.X_S), np.array(plant.U_S)
ALPHA = 1e-4
Z = stats.norm.ppf(1 - ALPHA / 2)  # two-sided normal quantile, ~3.9


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def instances():
    """200 accepted instances of 200 samples (numpy)."""
    d = sim.sample_instances(200, 200, gen(11))
    return {k: (v.numpy() if torch.is_tensor(v) else v) for k, v in d.items()}


def rk4_reference(x, u, p, Ts=plant.TS):
    """Classical RK4 written out here on numpy vectors, independently of plant.rk4_step."""
    f = lambda z: np.array(plant.rhs(z, u, p))  # noqa: E731
    k1 = f(x)
    k2 = f(x + 0.5 * Ts * k1)
    k3 = f(x + 0.5 * Ts * k2)
    k4 = f(x + Ts * k3)
    return x + Ts / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_noiseless_trajectory_is_the_rk4_recursion(instances):
    for i in range(5):
        p, u, xn = instances["params"][i], instances["u"][i], instances["x_noiseless"][i]
        x = xn[0].copy()
        np.testing.assert_array_equal(instances["x"][i, 0], x)  # same x0 for both
        for k in range(u.shape[0] - 1):
            x = rk4_reference(x, u[k], p)
            np.testing.assert_allclose(xn[k + 1], x, rtol=1e-12, atol=1e-10)


def _var_bounds(sigma2: float, n: int) -> tuple[float, float]:
    """Two-sided chi-square interval of a sample variance (known mean 0) of n draws."""
    return (sigma2 * stats.chi2.ppf(ALPHA / 2, n) / n,
            sigma2 * stats.chi2.ppf(1 - ALPHA / 2, n) / n)


def test_process_noise_has_covariance_diag_05(instances):
    x, u, p = instances["x"], instances["u"], instances["params"]
    # w[k] = x[k+1] - RK4(x[k], u[k]) for every instance and k, batched in numpy.
    comp = lambda a: [a[..., j] for j in range(a.shape[-1])]  # noqa: E731
    pk = [p[:, None, j] for j in range(plant.N_PARAMS)]
    pred = np.stack(plant.rk4_step(comp(x[:, :-1]), comp(u[:, :-1]), pk), axis=-1)
    w = (x[:, 1:] - pred).reshape(-1, 2)
    n = w.shape[0]
    for j, q in enumerate(plant.Q_DIAG):
        assert abs(w[:, j].mean()) < Z * np.sqrt(q / n)
        lo, hi = _var_bounds(q, n)
        assert lo < np.mean(w[:, j] ** 2) < hi
    # Cross-covariance 0: the product of independent N(0, 0.5) has std 0.5.
    assert abs(np.mean(w[:, 0] * w[:, 1])) < Z * np.sqrt(plant.Q_DIAG[0] * plant.Q_DIAG[1] / n)


def test_measurement_noise_has_variance_2(instances):
    v = (instances["y"][..., 0] - instances["x"][..., 1]).ravel()
    n = v.size
    assert abs(v.mean()) < Z * np.sqrt(plant.R_VAR / n)
    lo, hi = _var_bounds(plant.R_VAR, n)
    assert lo < np.mean(v**2) < hi


def test_parameters_uniform_in_box():
    p = sim.sample_params(4000, gen(3)).numpy()
    s = (p / NOMINAL - 1.0) / 0.2  # should be U[-1, 1] per parameter, independently
    for j, name in enumerate(plant.PARAM_NAMES):
        res = stats.kstest(s[:, j], "uniform", args=(-1.0, 2.0))
        assert res.pvalue > ALPHA / plant.N_PARAMS, name  # Bonferroni over 19 tests
    corr = np.corrcoef(s.T)[np.triu_indices(plant.N_PARAMS, 1)]
    assert np.abs(corr).max() < 4.5 / np.sqrt(len(s))


def test_x0_uniform_in_box():
    x0 = sim.sample_x0(4000, gen(4)).numpy()
    s = (x0 / X_S - 1.0) / 0.2
    for j in range(2):
        assert stats.kstest(s[:, j], "uniform", args=(-1.0, 2.0)).pvalue > ALPHA / 2
    assert abs(np.corrcoef(s.T)[0, 1]) < Z / np.sqrt(len(s))


def test_accepted_instances_stay_in_the_prior_box(instances):
    p, x0 = instances["params"], instances["x"][:, 0]
    assert np.all(p >= 0.8 * NOMINAL - 1e-12) and np.all(p <= 1.2 * NOMINAL + 1e-12)
    assert np.all(x0 >= 0.8 * X_S - 1e-12) and np.all(x0 <= 1.2 * X_S + 1e-12)


def _runs(seq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run lengths and run values of a 1-D sequence."""
    change = np.flatnonzero(np.diff(seq)) + 1
    starts = np.r_[0, change]
    ends = np.r_[change, len(seq)]
    return ends - starts, seq[starts]


def test_prbs_hold_lengths_uniform_2_to_10_and_signs():
    signs = sim.sample_prbs(200, 500, gen(5)).numpy()  # (n, T, 2)
    assert set(np.unique(signs)) == {-1.0, 1.0}
    holds = []
    for i in range(signs.shape[0]):
        for c in range(2):
            lengths, values = _runs(signs[i, :, c])
            assert np.all(values[1:] == -values[:-1])  # each level flips the sign
            holds.append(lengths[:-1])  # the last level is cut by the end of the record
    holds = np.concatenate(holds)
    assert holds.min() >= 2 and holds.max() <= 10
    counts = np.bincount(holds, minlength=11)[2:]
    assert stats.chisquare(counts).pvalue > ALPHA  # uniform over the 9 lengths 2..10
    # Random initial sign, independent per channel.
    first = signs[:, 0, :].ravel()
    assert stats.binomtest(int((first > 0).sum()), first.size).pvalue > ALPHA
    assert abs(np.corrcoef(signs[:, :, 0].ravel(), signs[:, :, 1].ravel())[0, 1]) < 0.05


def test_input_is_us_plus_minus_20(instances):
    du = instances["u"] - U_S
    np.testing.assert_allclose(np.abs(du), 20.0, rtol=0, atol=1e-12)


def test_no_instance_breaks_the_physical_range():
    d = sim.sample_instances(500, 500, gen(6))
    for key in ("x", "x_noiseless"):
        X2, P2 = d[key][..., 0].numpy(), d[key][..., 1].numpy()
        assert np.all(X2 > 0) and np.all(X2 <= 100) and np.all(P2 > 0)
    rate = d["n_rejected"] / (500 + d["n_rejected"])
    assert 0.02 < rate < 0.15  # SPEC: about 7%


@pytest.mark.parametrize(
    "X2, P2, ok",
    [
        (25.0, 50.0, True),
        (100.0, 50.0, True),
        (100.01, 50.0, False),
        (0.0, 50.0, False),
        (-1.0, 50.0, False),
        (25.0, 0.0, False),
        (25.0, -3.0, False),
        (float("nan"), 50.0, False),
        (25.0, float("nan"), False),
    ],
)
def test_in_physical_range(X2, P2, ok):
    x = torch.full((1, 10, 2), 30.0, dtype=torch.float64)
    x[0, 7] = torch.tensor([X2, P2])  # one offending sample suffices
    assert bool(sim.in_physical_range(x)[0]) is ok


def test_same_seed_same_set_other_seed_other_set():
    a = sim.sample_instances(20, 50, gen(7))
    b = sim.sample_instances(20, 50, gen(7))
    c = sim.sample_instances(20, 50, gen(8))
    for key in ("u", "y", "x", "x_noiseless", "params"):
        assert torch.equal(a[key], b[key]), key
        assert not torch.allclose(a[key], c[key]), key


# -- input kinds of plants in operation (SPEC 1.4) ---------------------------------------------
def _interior_runs(u: np.ndarray):
    """Hold lengths and levels of every channel of u (n, T, 2), the last (cut) run dropped,
    and the first too (an operating input's rest is not a hold of its steps)."""
    lengths, levels = [], []
    for i in range(u.shape[0]):
        for c in range(2):
            ln, lv = _runs(u[i, :, c])
            lengths.append(ln[1:-1])
            levels.append(lv[1:-1])
    return np.concatenate(lengths), np.concatenate(levels)


def test_steps_have_uniform_levels_in_the_band_and_log_uniform_holds():
    u = sim.sample_inputs(300, 3000, gen(31), sim.ClassPrior(inputs="steps")).numpy() - U_S
    assert np.abs(u).max() <= 20.0
    lengths, levels = _interior_runs(u)
    assert lengths.min() >= 1 and lengths.max() <= 500
    assert stats.kstest(levels / 20.0, stats.uniform(-1, 2).cdf).pvalue > ALPHA
    # P(hold <= h) = log(h + 1) / log(501): floor of exp(U log 501). Holds are sampled
    # independently, but longer ones are more often cut by the record's end (dropped here),
    # so compare over short holds only, where that bias is negligible.
    h = np.arange(1, 21)
    p = np.diff(np.log(np.r_[1, h + 1])) / np.log(501)  # P(hold = h), h = 1..20
    short = lengths[lengths <= 20]
    counts = np.bincount(short, minlength=21)[1:]
    assert stats.chisquare(counts, counts.sum() * p / p.sum()).pvalue > ALPHA


def test_operating_rests_at_exactly_u_s_then_moves():
    T = 1000
    prior = sim.ClassPrior(inputs="operating")
    u = sim.sample_inputs(200, T, gen(32), prior).numpy() - U_S
    for i in range(len(u)):
        at_rest = np.all(u[i] == 0.0, axis=1)
        rest = int(np.argmin(at_rest))  # first sample off u_s
        assert at_rest[:rest].all() and 0.1 * T - 1 <= rest <= 0.5 * T
        assert np.abs(u[i, rest:]).max() <= 20.0 and not at_rest[rest:].all()


def test_slow_prbs_has_its_amplitude_and_hold_range():
    # amplitudes are fractions of the class's band u_s +/- 20: 0.5 is +/-10
    prior = sim.ClassPrior(inputs="slow_prbs", slow_amplitude=(0.5, 0.5), slow_hold=(10, 100))
    u = sim.sample_inputs(100, 2000, gen(33), prior).numpy() - U_S
    np.testing.assert_allclose(np.abs(u), 10.0, rtol=0, atol=1e-12)
    lengths, levels = _interior_runs(u)
    assert lengths.min() >= 10 and lengths.max() <= 100
    assert stats.chisquare(np.bincount(lengths, minlength=101)[10:]).pvalue > ALPHA


def test_mixture_draws_each_kind_in_its_share():
    """The kinds are told apart by what only they do: the PRBS sits at exactly +/-20 with
    holds <= 10, an operating input starts at exactly u_s (both channels)."""
    n, T = 2000, 600
    u = sim.sample_inputs(n, T, gen(34), sim.ClassPrior(inputs="mixture")).numpy() - U_S
    weights = dict(sim.MIXTURE)
    is_prbs = np.array([np.all(np.abs(np.abs(ui) - 20.0) < 1e-12)
                        and _runs(ui[:, 0])[0][:-1].max() <= 10 for ui in u])
    is_operating = np.all(u[:, 0] == 0.0, axis=1)
    for found, kind in ((is_prbs, "prbs"), (is_operating, "operating")):
        share = weights[kind] / sum(weights.values())
        assert stats.binomtest(int(found.sum()), n, share).pvalue > ALPHA
    assert np.abs(u).max() <= 20.0


def test_sines_are_smooth_and_in_the_band():
    u = sim.sample_inputs(50, 500, gen(35), sim.ClassPrior(inputs="sines")).numpy() - U_S
    # amplitude >= band / 4 = 5, and 500 samples hold more than one period of the longest
    assert np.abs(u).max() <= 20.0 and np.abs(u).max(axis=1).min() >= 5.0 * 0.99
    # sample-to-sample change bounded by amplitude * 2 pi / shortest period
    assert np.abs(np.diff(u, axis=1)).max() <= 20.0 * 2 * np.pi / 30.0 + 1e-9


@pytest.mark.parametrize("kind", ["slow_prbs", "steps", "operating", "sines", "mixture"])
def test_every_kind_keeps_the_physical_range_rejection(kind):
    d = sim.sample_instances(100, 300, gen(36), sim.ClassPrior(inputs=kind))
    for key in ("x", "x_noiseless"):
        x = d[key].numpy()
        assert (x[..., 0] > 0).all() and (x[..., 0] <= 100).all() and (x[..., 1] > 0).all()


def test_an_unknown_kind_is_refused_with_the_known_ones():
    with pytest.raises(ValueError, match="operating"):
        sim.sample_inputs(2, 10, gen(1), sim.ClassPrior(inputs="chirp"))
