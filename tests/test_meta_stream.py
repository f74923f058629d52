"""The exported meta-filter and its streaming path against the full-window forward."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import CACHE_V1
from tolerances import assert_float32_close

from filters.meta import (
    CapacityError,
    FullWindowMetaFilter,
    MetaFilter,
    MetaFilterEngine,
)
from training.export import export_untrained
from training.model import PRESETS, StepGELU
from training.model import MetaFilter as MetaFilterModule
from training.simulate import sample_instances


@pytest.fixture(scope="module", params=[16, 0, "v1"], ids=["anchor16", "anchor0", "cache_v1"])
def model_path(tmp_path_factory, request):
    """Tiny models with a kept prefix of 16 samples (the preset) and without one, and an
    older export (kept prefix of 16) with the previous cache layout."""
    if request.param == "v1":
        return CACHE_V1
    return export_untrained(tmp_path_factory.mktemp("m") / "tiny.pt", preset="tiny", seed=3,
                            anchor=request.param)


def test_cache_layouts_old_and_new(model_path):
    engine = MetaFilterEngine(model_path)
    assert engine.strided_cache == (model_path != CACHE_V1)
    # Files with extend() rebuild a window from its cached prefix; the old file re-encodes it.
    assert engine.rebuild_from_prefix == (model_path != CACHE_V1 and engine.anchor > 0)


@pytest.mark.parametrize("after_gap", [True, False])
def test_extend_equals_forward_on_the_whole_window(tmp_path, streams, after_gap):
    """extend() after a prefill of the first `start` samples, into slots out of order, gives
    forward's estimates at the later positions (with and without the gap embedding), and
    leaves the prefix's keys and values as they were."""
    path = export_untrained(tmp_path / "tiny.pt", preset="tiny", seed=5)
    m = torch.jit.load(str(path)).eval()
    w = torch.from_numpy(streams[:, 100:100 + 50]).float()  # 4 windows of 50 samples
    start, slots = 16, torch.tensor([5, 0, 3, 1])
    gap_at = torch.full((4,), start if after_gap else 50, dtype=torch.long)
    with torch.inference_mode():
        ref_mean, ref_std = m.forward(w, gap_at)
        cache = m.new_cache(6)
        m.prefill(w[:, :start], cache, slots)
        prefix = cache[:, :, :, :, :start].clone()
        mean, std = m.extend(w[:, start:], cache, slots, start, after_gap)
        if after_gap:  # the gap embedding changes the estimates: the test can fail
            assert (m.forward(w)[0][:, start:] - ref_mean[:, start:]).abs().max() > 1e-3
    assert_float32_close(mean.numpy(), ref_mean[:, start:].numpy())
    assert_float32_close(std.numpy(), ref_std[:, start:].numpy())
    assert torch.equal(cache[:, :, :, :, :start], prefix)
    with pytest.raises(torch.jit.Error, match="do not fit n_ctx"):
        m.extend(w, m.new_cache(6), slots, 20, False)  # 20 + 50 > n_ctx = 64


@pytest.fixture(scope="module")
def streams():
    """Raw (u1, u2, y) streams of 4 instances x 300 samples: several re-anchorings at n_ctx=64."""
    d = sample_instances(4, 300, torch.Generator().manual_seed(11))
    return torch.cat([d["u"], d["y"]], dim=-1).numpy()


def windows(T: int, n_ctx: int, anchor: int) -> list[tuple[list[int], int | None]]:
    """The documented window rule, written independently of the engine: for each k, the
    sample indices of its window and the window's gap position (None: no gap)."""
    keep = (n_ctx - anchor) // 2
    start, gapped, out = 0, False, []
    for k in range(T):
        if (anchor if gapped else 0) + k - start + 1 > n_ctx:
            start, gapped = k - keep + 1, anchor > 0
        prefix = list(range(anchor)) if gapped else []
        out.append((prefix + list(range(start, k + 1)), anchor if gapped else None))
    return out


def test_streaming_gelu_is_gelu_and_stays_out_of_checkpoints():
    # The streaming step's GELU (elementwise ops on 0-dim constants) against torch's fused
    # exact GELU, over the range where GELU is neither ~0 nor ~x; float32 rounding apart.
    x = torch.linspace(-10.0, 10.0, 20001)
    assert (StepGELU()(x) - torch.nn.functional.gelu(x)).abs().max() < 4e-6
    # Its constants are not weights: checkpoints (state dicts) neither carry nor need them.
    model = MetaFilterModule(PRESETS["tiny"])
    assert not [k for k in model.state_dict() if "step_gelu" in k]
    # two constants in each block's MLP (2 blocks) and in the variance head
    assert len([k for k, _ in model.named_buffers() if "step_gelu" in k]) == 2 * 3


def test_exported_model_loads_with_torch_alone(model_path):
    code = (
        "import json, torch, sys; e={'meta.json': ''};"
        f"m=torch.jit.load({str(model_path)!r}, _extra_files=e); meta=json.loads(e['meta.json']);"
        "x, s = m(torch.zeros(2, 5, 3) + torch.tensor([191.7, 215.9, 49.7]));"
        "print(json.dumps({'shape': list(x.shape), 'sshape': list(s.shape), 'n_ctx': meta['n_ctx'],"
        " 'pos': bool((s > 0).all()), 'keys': sorted(meta)}))"
    )
    # A fresh interpreter that never imports the project.
    out = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True,
                         check=True, cwd="/")
    got = json.loads(out.stdout)
    assert got["shape"] == [2, 5, 2] and got["sshape"] == [2, 5, 2] and got["pos"]
    assert got["n_ctx"] == 64
    assert {"config", "normalisation", "state_names", "window_scheme"} <= set(got["keys"])


def test_streaming_equals_forward_on_its_window_across_refills(model_path, streams):
    engine = MetaFilterEngine(model_path)
    n_ctx, w = engine.n_ctx, streams[0]
    f = MetaFilter(engine)
    win = windows(len(w), n_ctx, engine.anchor)
    rebuilds = sum(len(win[k][0]) < len(win[k - 1][0]) for k in range(1, len(w)))
    assert rebuilds > 4
    gap_matters = False
    for k in range(len(w)):
        est = f.step(w[k, :2], w[k, 2:])
        idx, gap_at = win[k]
        assert len(idx) <= n_ctx
        ref_mean, ref_std = engine.forward(w[None, idx], gap_at)
        if gap_at is not None:  # the gap embedding changes the estimate: the test can fail
            plain, _ = engine.forward(w[None, idx])
            gap_matters |= bool(np.abs(plain[0, -1] - ref_mean[0, -1]).max() > 1e-3)
        assert est.k == k
        assert_float32_close(est.x_hat, ref_mean[0, -1])
        assert_float32_close(est.x_std, ref_std[0, -1])
    assert gap_matters == (engine.anchor > 0)


def test_batched_streams_of_different_lengths_equal_each_alone(model_path, streams):
    engine = MetaFilterEngine(model_path)
    alone = []
    for w in streams:
        f = MetaFilter(engine)
        alone.append(np.array([f.step(s[:2], s[2:]).x_hat for s in w]))
        f.close()
    # Start stream i at global tick 37*i, so lengths (and refill times) differ within a batch.
    offsets = [37 * i for i in range(len(streams))]
    ss = [engine.open() for _ in streams]
    got = [[] for _ in streams]
    for tick in range(len(streams[0]) + max(offsets)):
        rows = [i for i, o in enumerate(offsets) if 0 <= tick - o < len(streams[i])]
        w = np.stack([streams[i][tick - offsets[i]] for i in rows])
        res = engine.step_many([ss[i] for i in rows], w[:, :2], w[:, 2:])
        for i, r in zip(rows, res, strict=True):
            got[i].append(r.x_hat)
    for i in range(len(streams)):
        assert_float32_close(np.array(got[i]), alone[i])


def test_full_window_reference_is_the_papers_sliding_window(model_path, streams):
    engine = MetaFilterEngine(model_path)
    n_ctx, w = engine.n_ctx, streams[1][:150]
    full, stream = FullWindowMetaFilter(engine), MetaFilter(engine)
    for k in range(len(w)):
        e_full = full.step(w[k, :2], w[k, 2:])
        e_stream = stream.step(w[k, :2], w[k, 2:])
        ref, _ = engine.forward(w[None, max(0, k - n_ctx + 1):k + 1])
        assert_float32_close(e_full.x_hat, ref[0, -1])
        if k < n_ctx:  # both schemes read samples 0..k until the context is full
            assert_float32_close(e_stream.x_hat, e_full.x_hat)


@pytest.mark.parametrize("u, y", [
    ([1.0], [2.0]), ([1.0, 2.0, 3.0], [2.0]), ([1.0, float("nan")], [2.0]),
    ([1.0, 2.0], [float("inf")]), ([1.0, 2.0], [1.0, 2.0]),
])
def test_bad_sample_is_rejected_and_changes_nothing(model_path, streams, u, y):
    engine = MetaFilterEngine(model_path)
    f = MetaFilter(engine)
    w = streams[2]
    for k in range(10):
        f.step(w[k, :2], w[k, 2:])
    n_seen, pos, hist = f.stream.n_seen, f.stream.pos, f.stream.history.copy()
    with pytest.raises(ValueError):
        f.step(u, y)
    assert (f.stream.n_seen, f.stream.pos) == (n_seen, pos)
    np.testing.assert_array_equal(f.stream.history, hist)
    # and the stream goes on exactly as if the bad sample never came
    fresh = MetaFilter(engine)
    for k in range(11):
        ref = fresh.step(w[k, :2], w[k, 2:])
    assert_float32_close(f.step(w[10, :2], w[10, 2:]).x_hat, ref.x_hat)


def test_a_lone_stream_keeps_its_window_while_the_cache_grows(model_path, streams):
    """One stream steps alone (the one-stream path, its inputs preallocated) while other
    streams open and the shared cache is reallocated twice (8 -> 16 -> 32 slots)."""
    engine = MetaFilterEngine(model_path)
    n_ctx, w = engine.n_ctx, streams[0]
    win = windows(len(w), n_ctx, engine.anchor)
    f, others = MetaFilter(engine), []
    for k in range(len(w)):
        if k in (40, 90):  # open streams until the cache has to grow
            slots = engine.n_slots
            while engine.n_slots == slots:
                others.append(engine.open())
        est = f.step(w[k, :2], w[k, 2:])
        idx, gap_at = win[k]
        ref_mean, ref_std = engine.forward(w[None, idx], gap_at)
        assert_float32_close(est.x_hat, ref_mean[0, -1])
        assert_float32_close(est.x_std, ref_std[0, -1])
    assert engine.n_slots == 32


def test_capacity_is_bounded_and_slots_are_reused(model_path):
    engine = MetaFilterEngine(model_path, max_streams=3)
    s = [engine.open() for _ in range(3)]
    with pytest.raises(CapacityError):
        engine.open()
    engine.close(s[1])
    again = engine.open()
    assert again.slot == s[1].slot and engine.n_open == 3
    assert engine.n_slots == 3  # memory bounded by max_streams


@pytest.mark.parametrize("n", [5, 64, 65, 100, 219])
def test_restore_leaves_a_stream_where_streaming_would(model_path, streams, n):
    """Past n_ctx = 64 (n = 65: just rebuilt; 100, 219: later phases of the cycle)."""
    engine = MetaFilterEngine(model_path)
    w = streams[3]
    streamed = engine.open()
    for k in range(n):
        last = engine.step_many([streamed], w[k:k + 1, :2], w[k:k + 1, 2:])[0]
    restored = engine.open()
    first = engine.restore([restored], w[None, :n])[0]
    assert first.k == last.k == n - 1
    assert_float32_close(first.x_hat, last.x_hat)
    assert (restored.n_seen, restored.pos, restored.gapped) == (
        streamed.n_seen, streamed.pos, streamed.gapped)
    for k in range(n, n + 80):  # on through the next rebuild: the two stay equal
        a, b = engine.step_many([streamed, restored], w[[k, k], :2], w[[k, k], 2:])
        assert a.k == b.k == k
        assert_float32_close(b.x_hat, a.x_hat)


def test_streams_in_scattered_slots_equal_each_alone(model_path, streams):
    """Rows in any order, slots with holes between them: the same estimates."""
    engine = MetaFilterEngine(model_path)
    opened = [engine.open() for _ in range(9)]
    for s in opened[1::2]:
        engine.close(s)
    ss = opened[::2][::-1]  # slots 8, 6, 4, 2, 0: reversed, none adjacent
    alone = []
    for w in streams:
        f = MetaFilter(engine)
        alone.append(np.array([f.step(x[:2], x[2:]).x_hat for x in w[:120]]))
        f.close()
    got = np.array([[r.x_hat for r in engine.step_many(ss[:4], streams[:, k, :2],
                                                        streams[:, k, 2:])]
                    for k in range(120)])  # (k, stream, 2)
    assert_float32_close(got.transpose(1, 0, 2), np.array(alone))


def test_model_step_takes_rows_in_any_order(model_path, streams):
    """The exported step itself (not only the engine, which sorts) is exact for any order."""
    engine = MetaFilterEngine(model_path)
    ss = [engine.open() for _ in range(4)]
    for i, s in enumerate(ss):  # different lengths: masks in play
        engine.restore([s], streams[i:i + 1, :20 + 7 * i])
    w = torch.from_numpy(np.stack([streams[i, 20 + 7 * i] for i in range(4)])).float()
    slots = torch.tensor([s.slot for s in ss])
    pos = torch.tensor([s.pos for s in ss])
    order = torch.tensor([2, 0, 3, 1])
    with torch.inference_mode():
        cache = engine.cache.clone()
        sorted_mean, _ = engine.model.step(w, cache, slots, pos)
        shuffled_mean, _ = engine.model.step(w[order], engine.cache, slots[order], pos[order])
    assert_float32_close(shuffled_mean, sorted_mean[order])
