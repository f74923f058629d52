"""The meta-filter's estimates are physical by construction (SPEC 1.6): 0 < X2 <= 100 and
P2 > 0 for any finite input, through ``forward``, ``prefill`` and the streaming ``step``;
and the links that make them so leave the class's usual range unchanged."""

import numpy as np
import torch

from filters.meta import MetaFilterEngine
from training.export import default_normalisation, export, set_normalisation
from training.model import MetaFilter, ModelConfig
from training.train import TrainConfig, losses, normalised_params, state_weights

CFG = ModelConfig(n_layer=2, n_head=2, d_model=16, n_ctx=32, anchor=8)


def wild_model(seed: int = 0, head_scale: float = 50.0) -> MetaFilter:
    """Random weights with a state head large enough to push any linear output far out."""
    torch.manual_seed(seed)
    m = MetaFilter(CFG)
    set_normalisation(m, default_normalisation())
    with torch.no_grad():
        m.head.weight.normal_(0.0, head_scale)
        m.head.bias.normal_(0.0, head_scale)
    return m.eval()


def extreme_windows(rng: np.random.Generator, B: int, T: int) -> np.ndarray:
    """Raw (u1, u2, y) windows mixing ordinary, huge, tiny and float32-overflowing values."""
    pool = np.array([0.0, -1e300, 1e300, -1e30, 1e30, -1e6, 1e6, 1e-300, -5.0, 191.7, 50.0])
    w = rng.choice(pool, size=(B, T, 3))
    w[0] = rng.normal([191.7, 215.9, 49.7], [20, 20, 15], size=(T, 3))  # one ordinary window
    return w


def assert_physical(x_hat: np.ndarray) -> None:
    assert np.isfinite(x_hat).all()
    assert (x_hat[..., 0] > 0).all() and (x_hat[..., 0] <= 100).all()
    assert (x_hat[..., 1] > 0).all()


def test_forward_stays_physical_for_extreme_inputs():
    rng = np.random.default_rng(0)
    for seed in range(3):
        m = wild_model(seed)
        w = torch.from_numpy(extreme_windows(rng, 8, CFG.n_ctx)).float()  # 1e300 -> inf
        with torch.no_grad():
            x_hat, x_std = m(w)
        assert_physical(x_hat.numpy())
        assert torch.isfinite(x_std).all() and (x_std > 0).all()


def test_streaming_engine_stays_physical_for_extreme_inputs(tmp_path):
    """Through the exported TorchScript file and the service's engine, across a rebuild."""
    path = export(wild_model(1), CFG, tmp_path / "wild.pt", {"test": True})
    engine = MetaFilterEngine(path)
    rng = np.random.default_rng(1)
    streams = [engine.open() for _ in range(3)]
    w = extreme_windows(rng, 3, 2 * CFG.n_ctx + 5)  # past n_ctx: the window is rebuilt
    for k in range(w.shape[1]):
        with np.errstate(over="ignore"):  # 1e300 becomes inf in float32: on purpose
            out = engine.step_many(streams, w[:, k, :2], w[:, k, 2:])
        for est in out:
            assert_physical(np.asarray(est.x_hat)[None])


def test_links_are_the_identity_to_first_order_at_the_class_mean():
    """At the class mean the estimate equals the linear head's output with slope 1 (closed
    form of the sigmoid and softplus links), and P2's softplus is exact above 20 kPa."""
    m = wild_model()
    t = m.x_mean.clone().requires_grad_(True)
    x = m._physical(t)
    np.testing.assert_allclose(x.detach().numpy(), m.x_mean.numpy(), rtol=1e-5)
    for j in range(2):
        (g,) = torch.autograd.grad(x[j], t, retain_graph=True)
        np.testing.assert_allclose(g[j].item(), 1.0, rtol=1e-4)
    p2 = torch.tensor([[m.x_mean[0].item(), 20.5], [m.x_mean[0].item(), 300.0]])
    np.testing.assert_array_equal(m._physical(p2)[:, 1].numpy(), p2[:, 1].numpy())
    # X2: 100 * sigmoid(c0 + c1 (t - mean)) against its closed form
    p = m.x_mean[0].item() / 100.0
    c1 = 1.0 / (100.0 * p * (1 - p))
    for t0 in (-30.0, 5.0, 60.0, 500.0):
        want = 100.0 / (1 + np.exp(-(np.log(p / (1 - p)) + c1 * (t0 - m.x_mean[0].item()))))
        got = m._physical(torch.tensor([t0, 50.0]))[0].item()
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_auxiliary_head_loss_is_the_mse_on_normalised_parameters():
    torch.manual_seed(2)
    cfg = ModelConfig(n_layer=1, n_head=1, d_model=8, n_ctx=16, n_aux=19)
    m = MetaFilter(cfg)
    set_normalisation(m, default_normalisation())
    from plants import evaporator as plant

    nominal = torch.tensor(plant.NOMINAL, dtype=torch.float64)
    draws = torch.rand(3, 19, dtype=torch.float64) * 2 - 1
    params = normalised_params(nominal * (1 + 0.2 * draws), TrainConfig().prior())
    np.testing.assert_allclose(params.numpy(), draws.numpy() * np.sqrt(3), rtol=1e-10)
    w = torch.randn(3, 16, 3) * torch.tensor([20.0, 20.0, 15.0]) + torch.tensor(
        [191.7, 215.9, 49.7])
    weights = state_weights(m, TrainConfig())
    total, mse, nll, aux, _ = losses(m, w, torch.rand(3, 16, 2) * 40, weights, None,
                                     params.float(), 0.5)
    p_hat = m.param_head(m.ln_f(m._encode(m.normalise(w), False, None)[0]))
    want = ((p_hat - params.float()[:, None]) ** 2).mean()
    np.testing.assert_allclose(aux.item(), want.item(), rtol=1e-5)
    np.testing.assert_allclose(total.item(), (mse + nll + 0.5 * aux).item(), rtol=1e-6)
