"""Training: a tiny config learns, checkpoints resume exactly, the export carries its config."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from filters.meta import MetaFilterEngine
from training.export import export_checkpoint, read_meta
from training.model import MetaFilter, ModelConfig
from training.train import (
    TrainConfig,
    WindowStream,
    learning_rate,
    parse_args,
    train,
)


def tiny(tmp_path, **kw) -> TrainConfig:
    base = dict(preset="tiny", iters=60, batch_size=8, lr=3e-3, warmup=5, val_size=16,
                val_every=20, pool_size=32, threads=1, out=str(tmp_path / "run"),
                export=str(tmp_path / "m.pt"), progress=False, ckpt_every=20)
    base.update(kw)
    return TrainConfig(**base)


def test_validation_loss_falls_and_export_is_usable(tmp_path):
    summary = train(tiny(tmp_path))
    hist = summary["history"]
    assert hist[-1]["loss"] < hist[0]["loss"] - 0.02
    meta = read_meta(tmp_path / "m.pt")
    expected = ModelConfig(n_layer=2, n_head=2, d_model=16, n_ctx=64, anchor=16)
    assert meta["config"] == json.loads(json.dumps(dataclasses.asdict(expected)))
    assert meta["training"]["iters"] == 60
    engine = MetaFilterEngine(tmp_path / "m.pt")
    assert engine.n_ctx == 64
    # The checkpoint exports to the same model (the path for interrupted runs).
    again = export_checkpoint(tmp_path / "run" / "ckpt.pt", tmp_path / "again.pt")
    assert again["iters"] == 60 and again["history"] == hist
    w = np.random.default_rng(0).normal([191.7, 215.9, 47.5], [20, 20, 15], size=(2, 30, 3))
    a = engine.forward(w)
    b = MetaFilterEngine(tmp_path / "again.pt").forward(w)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_checkpoint_exports_with_the_model_config_it_was_trained_with(tmp_path):
    train(tiny(tmp_path, iters=4, val_every=4, ckpt_every=4, anchor=0))
    export_checkpoint(tmp_path / "run" / "ckpt.pt", tmp_path / "again.pt")
    assert read_meta(tmp_path / "again.pt")["config"]["anchor"] == 0  # the preset says 16
    assert MetaFilterEngine(tmp_path / "again.pt").anchor == 0


def test_training_windows_are_from_the_start_mid_trajectory_or_anchored(tmp_path):
    """Each window is located in its pool trajectory, independently of how it was cut."""
    cfg = tiny(tmp_path, pool_size=16)
    n_ctx, anchor = 64, 16
    stream = WindowStream(cfg, n_ctx, anchor, torch.Generator().manual_seed(5))
    kinds = {"start": 0, "mid": 0, "anchored": 0}
    for _ in range(20):
        w, x, gap_at, _ = stream.next(16)
        pool_w, pool_x = stream.pool["w"], stream.pool["x"]
        for b in range(len(w)):
            # where the window's last sample lies in the pool (samples are continuous draws)
            row, end = (torch.nonzero((pool_w == w[b, -1]).all(dim=-1))[0]).tolist()
            traj, g = pool_w[row], int(gap_at[b])
            if g == n_ctx:  # plain: one contiguous run
                s0 = end - n_ctx + 1
                assert torch.equal(traj[s0:end + 1], w[b])
                assert torch.equal(pool_x[row, s0:end + 1], x[b])
                kinds["start" if s0 == 0 else "mid"] += 1
            else:  # anchored: the trajectory's start, then a later contiguous run
                assert g == anchor
                s1 = end - (n_ctx - anchor) + 1
                assert s1 > anchor  # a real gap
                assert torch.equal(traj[:anchor], w[b, :anchor])
                assert torch.equal(traj[s1:end + 1], w[b, anchor:])
                assert torch.equal(pool_x[row, :anchor], x[b, :anchor])
                assert torch.equal(pool_x[row, s1:end + 1], x[b, anchor:])
                kinds["anchored"] += 1
    n = sum(kinds.values())
    assert abs(kinds["start"] / n - cfg.p_start) < 0.08
    assert abs(kinds["anchored"] / n - cfg.p_anchor) < 0.08


def test_resume_continues_where_it_stopped(tmp_path):
    full = train(tiny(tmp_path / "a", iters=40, val_every=40))
    train(tiny(tmp_path / "b", iters=40, val_every=40, stop_at=20))  # checkpoint at 20
    resumed = train(tiny(tmp_path / "b", iters=40, val_every=40, resume=True))
    assert resumed["iters"] == 40
    assert resumed["history"][-1]["loss"] == pytest.approx(full["history"][-1]["loss"], rel=1e-4)


def test_y_skip_starts_from_the_measurement():
    """Zero-initialised state head: the P2 estimate is exactly y, the X2 estimate the mean."""
    torch.manual_seed(0)
    m = MetaFilter(ModelConfig(n_layer=1, n_head=1, d_model=8, n_ctx=16)).eval()
    with torch.no_grad():
        m.in_mean.copy_(torch.tensor([190.0, 215.0, 47.0]))
        m.in_std.copy_(torch.tensor([20.0, 20.0, 15.0]))
        m.x_mean.copy_(torch.tensor([27.0, 47.0]))
        m.x_std.copy_(torch.tensor([16.0, 15.0]))
        m.set_links()
        w = torch.tensor([[[190.0, 200.0, 51.0], [210.0, 230.0, 44.0]]])
        x_hat, x_std = m(w)
    np.testing.assert_allclose(x_hat[0, :, 1].numpy(), [51.0, 44.0], atol=1e-4)
    np.testing.assert_allclose(x_hat[0, :, 0].numpy(), [27.0, 27.0], atol=1e-4)
    assert (x_std > 0).all()


def test_schedule_warms_up_then_decays_to_min_lr():
    cfg = TrainConfig(lr=1e-3, min_lr=1e-5, warmup=10, iters=110)
    assert learning_rate(cfg, 0) == pytest.approx(1e-4)
    assert learning_rate(cfg, 9) == pytest.approx(1e-3)
    assert learning_rate(cfg, 60) == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert learning_rate(cfg, 110) == pytest.approx(1e-5)
    # a wall-time budget that is used up anneals fully whatever the iteration
    assert learning_rate(cfg, 20, time_frac=1.0) == pytest.approx(1e-5)


def test_cli_types_are_checked():
    cfg = parse_args(["--preset", "tiny", "--iters", "7", "--lr", "0.01", "--no-progress"])
    assert (cfg.iters, cfg.lr, cfg.progress) == (7, 0.01, False)
    with pytest.raises(SystemExit):
        parse_args(["--iters", "seven"])
    with pytest.raises(SystemExit):
        parse_args(["--preset", "huge"])


def test_wsd_schedule_is_constant_then_decays_linearly():
    cfg = TrainConfig(lr=1e-3, min_lr=1e-5, warmup=10, schedule="wsd", iters=100)
    assert learning_rate(cfg, 0) == pytest.approx(1e-4)
    assert learning_rate(cfg, 50) == learning_rate(cfg, 10_000) == pytest.approx(1e-3)
    assert learning_rate(cfg, 50, decay_frac=0.5) == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert learning_rate(cfg, 50, decay_frac=2.0) == pytest.approx(1e-5)


def test_wsd_sitting_keeps_the_constant_rate_checkpoint_and_exports_the_decayed_branch(
        tmp_path):
    from training.export import load_checkpoint

    cfg = tiny(tmp_path, iters=100_000, schedule="wsd", stop_minutes=0.06, decay_minutes=0.03,
               val_every=10_000, ckpt_every=10_000)
    summary = train(cfg)
    ck = load_checkpoint(tmp_path / "run" / "ckpt.pt")
    assert 0 < ck["iter"] < summary["iters"]  # the checkpoint is where the decay began
    assert summary["weights"] == f"decayed branch from the checkpoint at iteration {ck['iter']}"
    # a continuation takes the run's config from the checkpoint and goes on from there
    again = parse_args(["--out", str(tmp_path / "run"), "--resume", "--stop-at",
                        str(ck["iter"] + 3), "--no-progress"])
    assert again.schedule == "wsd" and again.iters == 100_000 and again.stop_at == ck["iter"] + 3
    assert train(again)["iters"] == ck["iter"] + 3
    assert again.decay_minutes == 0.03  # left out: the run's own
    # an option given at its default still counts: a sitting without a decay
    plain = parse_args(["--out", str(tmp_path / "run"), "--resume", "--decay-minutes", "0"])
    assert plain.decay_minutes == 0.0 and plain.schedule == "wsd"


def test_reexport_keeps_the_weights_config_and_summary(tmp_path):
    from training.export import export_untrained, reexport

    src = export_untrained(tmp_path / "a.pt", anchor=8)
    reexport(src, tmp_path / "b.pt")
    a, b = read_meta(src), read_meta(tmp_path / "b.pt")
    assert a["config"] == b["config"] and a["training"] == b["training"]
    w = np.random.default_rng(3).normal([191.7, 215.9, 47.5], [20, 20, 15], size=(2, 40, 3))
    for x, y in zip(MetaFilterEngine(src).forward(w), MetaFilterEngine(tmp_path / "b.pt")
                    .forward(w), strict=True):
        np.testing.assert_array_equal(x, y)


def test_a_run_grown_from_a_shallower_checkpoint_starts_as_its_function(tmp_path):
    """``--init-from``: 2 trained layers into a 3-layer model, the third the identity; the
    grown run then trains from there."""
    train(tiny(tmp_path, iters=20, val_every=20))
    src_ckpt = tmp_path / "run" / "ckpt.pt"
    ck = torch.load(src_ckpt, weights_only=True)
    src = MetaFilter(ModelConfig(**ck["model_cfg"]))
    src.load_state_dict(ck["ema"])
    from training.train import grow_from

    cfg3 = dataclasses.replace(ModelConfig(**ck["model_cfg"]), n_layer=3)
    grown = MetaFilter(cfg3)
    new = grow_from(grown, ck["ema"])
    assert new and all(n.startswith("blocks.2.") for n in new)
    w = torch.from_numpy(np.random.default_rng(1).normal(
        [191.7, 215.9, 47.5], [20, 20, 15], size=(3, 40, 3))).float()
    src.eval(), grown.eval()
    with torch.no_grad():
        for a, b in zip(src(w), grown(w), strict=True):
            torch.testing.assert_close(b, a, atol=1e-6, rtol=0)
    # a width change is refused (only depth may grow)
    with pytest.raises(ValueError, match="only depth"):
        grow_from(MetaFilter(dataclasses.replace(cfg3, d_model=32)), ck["ema"])
    bad = {**ck["ema"], "blocks.1.mlp.fc.weight": torch.zeros(3, 3)}  # a source block, reshaped
    with pytest.raises(ValueError, match="blocks.1.mlp.fc.weight"):
        grow_from(MetaFilter(cfg3), bad)
    # and the run itself: the grown run's model trains from there
    summary = train(tiny(tmp_path, iters=20, val_every=20, n_layer=3, init_from=str(src_ckpt),
                         out=str(tmp_path / "grown"), export=str(tmp_path / "g.pt")))
    assert read_meta(tmp_path / "g.pt")["config"]["n_layer"] == 3
    assert summary["history"][-1]["iter"] == 20


def test_a_quadruple_tank_model_follows_its_class(tmp_path):
    """--plant quadruple_tank: four states, two outputs each skipped onto its level (y/kc at
    the start), the range 0 < h <= 40, meta.json naming the class and its fingerprint, and
    the streaming engine equal to forward on the class's samples."""
    from plants import registry

    qt = registry.builtin("quadruple_tank")
    summary = train(tiny(tmp_path, plant="quadruple_tank", iters=6, val_every=6,
                         aux_weight=0.2))
    assert summary["train_config"]["plant"] == "quadruple_tank"
    meta = read_meta(tmp_path / "m.pt")
    assert meta["plant"]["name"] == "quadruple_tank"
    assert meta["plant"]["fingerprint"] == qt.fingerprint
    assert meta["state_names"] == ["h1", "h2", "h3", "h4"]
    assert meta["input_names"] == ["v1", "v2", "y_y1", "y_y2"]
    cfg = meta["config"]
    assert (cfg["n_u"], cfg["n_y"], cfg["n_x"], cfg["n_aux"]) == (2, 2, 4, 12)
    assert cfg["skip_links"] == [[0, 0, 1.0], [1, 1, 1.0]]
    assert cfg["x_bounds"] == [[0.0, 40.0]] * 4
    assert meta["input_support"] == {"u_low": [2.0, 2.0], "u_high": [4.0, 4.0]}
    norm = meta["normalisation"]  # y_j = 0.5 h_j gets h_j's constants through kc
    np.testing.assert_allclose(norm["in_mean"][2:], 0.5 * np.array(norm["x_mean"][:2]),
                               rtol=1e-6)
    np.testing.assert_allclose(norm["in_std"][2:], 0.5 * np.array(norm["x_std"][:2]), rtol=1e-6)

    # An untrained head: the lower levels start at y / kc (through the link into 0..40).
    torch.manual_seed(0)
    mcfg = ModelConfig(**{k: tuple(map(tuple, v)) if k in ("x_bounds", "skip_links") else v
                          for k, v in cfg.items()})
    m = MetaFilter(mcfg).eval()
    with torch.no_grad():
        for key in ("in_mean", "in_std", "x_mean", "x_std"):
            getattr(m, key).copy_(torch.tensor(norm[key]))
        m.set_links()
        w = torch.tensor([[[3.0, 3.0, 6.0, 6.5], [3.5, 2.5, 6.2, 6.1]]])
        x_hat, _ = m(w)
        t = torch.cat([w[0, :, 2:] / 0.5, m.x_mean[2:].expand(2, 2)], dim=1)
        expected = m._physical(t)
    np.testing.assert_allclose(x_hat[0].numpy(), expected.numpy(), rtol=1e-5)
    np.testing.assert_allclose(x_hat[0, :, :2].numpy(), [[12, 13], [12.4, 12.2]], atol=0.02)

    engine = MetaFilterEngine(tmp_path / "m.pt")
    rng = np.random.default_rng(1)
    w = np.concatenate([rng.uniform(2, 4, (1, 40, 2)), rng.uniform(5, 7, (1, 40, 2))], -1)
    mean, _ = engine.forward(w)
    assert mean.shape == (1, 40, 4) and ((mean > 0) & (mean <= 40)).all()
    stream = engine.open()
    for k in range(40):
        est = engine.step_many([stream], w[:, k, :2], w[:, k, 2:])[0]
        np.testing.assert_allclose(est.x_hat, mean[0, k], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="u of length 2 and y of length 2"):
        engine.step_many([stream], np.ones((1, 2)), np.ones((1, 1)))
