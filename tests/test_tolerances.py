"""The float32 tolerance of tests/tolerances.py still catches the errors the path-equality
tests exist for: a shifted position, a mask that lets one sample too many in, a stale row in
the KV cache. Each broken path is compared with the right one exactly as those tests compare
two paths, and must fail by a wide margin."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tolerances import assert_float32_close, float32_tolerance

from filters.meta import MetaFilterEngine
from training.export import export_untrained
from training.simulate import sample_instances


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    return MetaFilterEngine(export_untrained(tmp_path_factory.mktemp("m") / "tiny.pt",
                                             preset="tiny", seed=3))


@pytest.fixture(scope="module")
def streams():
    d = sample_instances(4, 60, torch.Generator().manual_seed(11))
    return torch.cat([d["u"], d["y"]], dim=-1).numpy()


def margin(broken: np.ndarray, right: np.ndarray) -> float:
    """How many times the tolerance the broken path's worst element is off."""
    tol = float32_tolerance()
    return float((np.abs(broken - right) / (tol["atol"] + tol["rtol"] * np.abs(right))).max())


def step_after(engine, streams, n: int, corrupt=None, pos_shift: int = 0) -> np.ndarray:
    """Restore each stream with its first n samples, then the model's step on sample n."""
    ss = [engine.open() for _ in streams]
    try:
        for i, s in enumerate(ss):
            engine.restore([s], streams[i:i + 1, :n])
        w = torch.from_numpy(streams[:, n]).float()
        slots = torch.tensor([s.slot for s in ss])
        pos = torch.tensor([s.pos for s in ss]) + pos_shift
        with torch.inference_mode():
            cache = engine.cache.clone()
            if corrupt is not None:
                corrupt(cache, ss)
            mean, _ = engine.model.step(w, cache, slots, pos)
        return mean.numpy()
    finally:
        for s in ss:
            engine.close(s)


def test_the_right_paths_agree(engine, streams):
    """The baseline the breaks are measured against: step after a restore equals forward."""
    right = step_after(engine, streams, 30)
    ref = np.stack([engine.forward(streams[i:i + 1, :31])[0][0, -1] for i in range(4)])
    assert_float32_close(right, ref)


def test_a_shifted_position_is_caught(engine, streams):
    right = step_after(engine, streams, 30)
    broken = step_after(engine, streams, 30, pos_shift=1)
    with pytest.raises(AssertionError):
        assert_float32_close(broken, right)
    assert margin(broken, right) > 10


def test_a_mask_that_lets_one_more_sample_in_is_caught(engine, streams):
    """The window of samples 1..30 against 0..30: one older sample seen (or dropped)."""
    right = np.stack([engine.forward(streams[i:i + 1, 1:31])[0][0, -1] for i in range(4)])
    broken = np.stack([engine.forward(streams[i:i + 1, 0:31])[0][0, -1] for i in range(4)])
    with pytest.raises(AssertionError):
        assert_float32_close(broken, right)
    assert margin(broken, right) > 10


def test_a_stale_cache_row_is_caught(engine, streams):
    """One cached position of each stream holds another stream's keys and values."""
    def stale(cache, ss):
        before = cache.clone()  # (layer, k/v, slot, head, position, d_head)
        for j, s in enumerate(ss):
            donor = ss[(j + 1) % len(ss)].slot
            cache[:, :, s.slot, :, 10] = before[:, :, donor, :, 10]
    right = step_after(engine, streams, 30)
    broken = step_after(engine, streams, 30, corrupt=stale)
    with pytest.raises(AssertionError):
        assert_float32_close(broken, right)
    assert margin(broken, right) > 10
