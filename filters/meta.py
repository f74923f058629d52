"""The meta-filter backend: a TorchScript model streamed with a shared, re-anchored KV cache.

Window scheme (exact, documented in the model's ``meta.json``). Let ``N = n_ctx`` and
``P = anchor`` (the model's kept prefix, ``config["anchor"]``; 0 for models without one).
Stream sample k is estimated from the samples of its current *window*:

* while ``k < N`` the window is samples 0..k, as in the paper;
* when the window would exceed N samples it is rebuilt: samples 0..P-1 (the start of the
  stream, whose cached keys and values never change), then the latest ``(N - P) // 2``
  samples (the new one included), marked by the model's gap embedding. The latest samples
  are encoded in one pass after the prefix, whose cached keys and values stay where they
  are (``extend``; files exported before it re-encode the whole window with ``prefill``),
  and streaming goes on one cached sample at a time.

So once a stream is longer than N its window is the stream's first P samples followed by
between ``(N - P) // 2`` and ``N - P`` of the latest ones, and each estimate equals the model's
``forward(window, gap_at=P)`` on exactly that window (tested to 1e-5). Why keep the start: the
transient from x0 (near x_s) is what pins down the unmeasured X2; windows of recent samples
alone lose it, and x1 degrades past N. The paper's reference, a full recompute on the last N
samples at every step, is :class:`FullWindowMetaFilter`.

All streams share one cache tensor (one slot per stream), so :meth:`MetaFilterEngine.step_many`
advances many streams, of different lengths, in one batched model call. Cache layout (models
exported with ``cache_layout()``): ``(layer, key|value, slot, head, position, d_head)``, so the
streams of consecutive slots are one strided view per layer and a step reads every stream's
cache where it lies, without gathering it. The engine gives out the lowest free slot and
hands the model a round's rows sorted by slot, so a round of the streams opened together is
one view. Files exported before that layout ((layer, slot, position, key|value, head,
d_head), a gather per step) still load and give the same estimates, only slower.
The cache is float32 by default (estimates equal ``forward``); ``kv_bf16`` keeps keys and
values in bfloat16 (half the bytes a batched step reads; estimates then differ from
``forward``'s by that rounding, see ``benchmarks.latency``).
The engine is not thread-safe: call it from one thread.
"""

from __future__ import annotations

import hashlib
import heapq
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from filters.base import Estimate

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "meta_filter.pt"


def freeze(model: torch.jit.ScriptModule) -> torch.jit.ScriptModule:
    """The model with its weights folded in as constants (``torch.jit.freeze``), keeping the
    streaming methods: the same arithmetic without an attribute lookup at every use of a
    parameter (a one-stream step is about 150 small operations, mostly overhead)."""
    keep = [name for name in ("step", "step_one", "prefill", "extend", "new_cache",
                              "cache_layout") if hasattr(model, name)]
    return torch.jit.freeze(model, preserved_attrs=keep)


def file_digest(path: str | os.PathLike) -> str:
    """``sha256:<hex>`` of a file's bytes: which model answers, in /readyz and snapshots."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def check_model_class(meta: dict, plant) -> None:
    """``ValueError`` unless the model whose ``meta.json`` is ``meta`` serves the plant class
    ``plant`` (a :class:`plants.declaration.PlantClass`) as it is declared today: the same
    name and fingerprint (SPEC 11.2). A model from before plant classes (no ``plant`` in its
    metadata) is the evaporator's."""
    rec = meta.get("plant") or {"name": "evaporator"}
    if rec.get("name") != plant.name:
        raise ValueError(f"a model of the class {rec.get('name')!r}, not {plant.name!r}")
    if rec.get("fingerprint", plant.fingerprint) != plant.fingerprint:
        raise ValueError(f"a model trained on the class {plant.name!r} with fingerprint "
                         f"{rec['fingerprint']}; its declaration has changed since "
                         f"(fingerprint {plant.fingerprint})")


class CapacityError(RuntimeError):
    """Every cache slot is taken: close a stream first or raise ``max_streams``."""


@dataclass(eq=False)
class MetaStream:
    """One stream's state: its cache slot, its first and latest raw samples and counters."""

    slot: int
    history: np.ndarray  # (n_ctx, nu + ny) ring buffer of raw (u, y) (the evaporator: 3)
    prefix: np.ndarray  # (anchor, nu + ny) the stream's first samples, kept in every window
    n_seen: int = 0  # samples consumed so far (the next one is k = n_seen)
    pos: int = 0  # samples in the current window, i.e. cache positions in use
    gapped: bool = False  # the window has been rebuilt: prefix, gap, latest samples
    open: bool = True

    def recent(self, m: int) -> np.ndarray:
        """The latest m samples (m <= min(n_seen, n_ctx)), oldest first: (m, nu + ny)."""
        n_ctx, end = len(self.history), self.n_seen % len(self.history)
        start = (self.n_seen - m) % n_ctx
        if m == 0:
            return self.history[:0].copy()
        if start < end or end == 0:  # one slice (copied), else two (a fancy index is 3x slower)
            return self.history[start:end or n_ctx].copy()
        return np.concatenate((self.history[start:], self.history[:end]))


def _check_sample(u, y, n_u: int = 2, n_y: int = 1) -> np.ndarray:
    """(u (n_u,), y (n_y,)) -> raw token (n_u + n_y,) float64, or ValueError saying what is
    wrong."""
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if u.shape != (n_u,) or y.shape != (n_y,):
        raise ValueError(f"expected u of length {n_u} and y of length {n_y}, got {u.size} "
                         f"and {y.size}")
    w = np.concatenate([u, y])
    if not np.isfinite(w).all():
        raise ValueError("u and y must be finite numbers")
    return w


class MetaFilterEngine:
    """Owns the TorchScript model and the KV cache of every meta-filter stream."""

    def __init__(self, model_path: str | os.PathLike = DEFAULT_MODEL, max_streams: int = 256,
                 threads: int | None = None, kv_bf16: bool = False):
        if threads:
            torch.set_num_threads(threads)
        extra = {"meta.json": ""}
        model = torch.jit.load(str(model_path), map_location="cpu", _extra_files=extra)
        self.model = freeze(model.eval())
        # A lone stream's step through torch's inference rewrites of the frozen graph: the
        # same estimates, about 9 % faster at B = 1 (and slower for batches, so only there).
        # Its own frozen copy: optimize_for_inference rewrites the module it is given.
        # Files with step_one() take a lone stream's place as plain ints (no index tensors,
        # runs or masks to work out: about 12 % of a one-stream step, measured here).
        self._step_one = hasattr(model, "step_one")
        lone = ["step", "step_one"] if self._step_one else ["step"]
        self._lone = torch.jit.optimize_for_inference(freeze(model), other_methods=lone)
        self.meta: dict = json.loads(extra["meta.json"])
        self.model_path = str(model_path)
        self.digest = file_digest(model_path)
        self.n_ctx: int = int(self.meta["n_ctx"])
        self.n_x: int = int(self.meta["config"]["n_x"])
        # the sizes of the model's class (the evaporator's files before plant classes: 2, 1)
        self.n_u: int = int(self.meta["config"].get("n_u", 2))
        self.n_y: int = int(self.meta["config"].get("n_y", 1))
        self.n_in = self.n_u + self.n_y
        self.anchor: int = int(self.meta["config"].get("anchor", 0))
        self.keep = (self.n_ctx - self.anchor) // 2  # latest samples kept at a rebuild
        if not 0 <= self.anchor < self.n_ctx - 1:
            raise ValueError(f"model anchor {self.anchor} does not fit its n_ctx {self.n_ctx}")
        self.max_streams = max_streams
        self._capacity = 0
        # Older exported files have no cache_layout(): their cache is slot-major at dim 1.
        self.strided_cache = hasattr(self.model, "cache_layout")
        self._slot_dim = 2 if self.strided_cache else 1
        # Models with extend() rebuild a window without re-encoding its kept prefix (whose
        # keys and values never change); older files re-encode the whole window.
        self.rebuild_from_prefix = self.anchor > 0 and hasattr(self.model, "extend")
        # kv_bf16: keys and values in bfloat16, half the bytes a step reads (the attention
        # reads every stream's whole window at every step: memory-bound). Estimates then
        # differ from forward's by that rounding (measured by benchmarks.latency).
        self.kv_bf16 = kv_bf16
        with torch.inference_mode():
            self.cache = self._new_cache(0)
        self._free: list[int] = []  # a heap: the lowest free slot first keeps streams packed
        self._grow(min(8, max_streams))
        # A lone stream's inputs, written in place through numpy views: building its four
        # small tensors anew took about 20 us of a ~350 us one-stream step (profiled here).
        self._lone_w = torch.zeros(1, self.n_in)
        self._lone_where = torch.zeros(3, dtype=torch.long)  # slot, pos, after_gap
        self._lone_w_np, self._lone_where_np = self._lone_w.numpy(), self._lone_where.numpy()
        self._lone_where_args = [self._lone_where[i:i + 1]
                                 for i in range(3 if self.anchor else 2)]

    @property
    def n_open(self) -> int:
        return self._capacity - len(self._free)

    @property
    def n_slots(self) -> int:
        """Streams the cache tensor has room for now (it grows up to ``max_streams``)."""
        return int(self.cache.shape[self._slot_dim])

    def _new_cache(self, n_slots: int) -> torch.Tensor:
        if not self.kv_bf16:
            return self.model.new_cache(n_slots)
        try:
            return self.model.new_cache(n_slots, True)
        except RuntimeError:  # a file exported before the option: new_cache(n) only
            raise ValueError(f"{self.model_path} has no bfloat16 cache (exported before it); "
                             "export it again with `python -m training.export --model "
                             f"{self.model_path} --out NEW.pt`, or keep the float32 cache") \
                from None

    def _grow(self, capacity: int) -> None:
        """Enlarge the cache to ``capacity`` slots (doubling, so amortised O(1) per stream)."""
        with torch.inference_mode():
            extra = self._new_cache(capacity - self._capacity)
            self.cache = torch.cat([self.cache, extra], dim=self._slot_dim)
        for slot in range(self._capacity, capacity):
            heapq.heappush(self._free, slot)
        self._capacity = capacity

    def open(self) -> MetaStream:
        if not self._free:
            if self._capacity >= self.max_streams:
                raise CapacityError(f"all {self.max_streams} meta-filter streams are in use")
            self._grow(min(self.max_streams, max(1, 2 * self._capacity)))
        slot = heapq.heappop(self._free)
        return MetaStream(slot=slot, history=np.zeros((self.n_ctx, self.n_in)),
                          prefix=np.zeros((self.anchor, self.n_in)))

    def close(self, stream: MetaStream) -> None:
        if stream.open:
            stream.open = False
            heapq.heappush(self._free, stream.slot)

    @staticmethod
    def reset(stream: MetaStream) -> None:
        stream.n_seen = stream.pos = 0
        stream.gapped = False

    def latest_in_window(self, n: int) -> int:
        """How many of the latest samples the window holds after n samples (besides the kept
        prefix once it has been rebuilt): n up to n_ctx, then from ``keep`` up to
        ``n_ctx - anchor``, rebuilt back to ``keep`` when full."""
        if n <= self.n_ctx:
            return n
        return self.keep + (n - self.n_ctx - 1) % (self.n_ctx - self.anchor - self.keep + 1)

    def restore(self, streams: list[MetaStream], w: np.ndarray) -> list[Estimate]:
        """Bring fresh streams, in one batched pass, to where streaming the raw samples
        w (B, n, nu + ny) one by one would have left them: the same window, cache contents and
        counters. Returns each stream's estimate at k = n - 1 (a stream restored from its
        record, e.g. after a restart; the benchmarks start long streams this way)."""
        w = np.asarray(w, dtype=np.float64)
        B, n = w.shape[:2]
        if w.shape != (len(streams), n, self.n_in) or n < 1 or not np.isfinite(w).all():
            raise ValueError(f"expected finite samples of shape ({len(streams)}, n >= 1, "
                             f"{self.n_in}), "
                             f"got {w.shape}")
        if any(not s.open or s.n_seen for s in streams):
            raise ValueError("restore takes fresh, open streams")
        latest = self.latest_in_window(n)
        gapped = n > self.n_ctx and self.anchor > 0
        window = np.concatenate([w[:, :self.anchor], w[:, n - latest:]], axis=1) if gapped \
            else w[:, n - latest:]
        slots = torch.tensor([s.slot for s in streams])
        with torch.inference_mode():
            x = torch.from_numpy(window).float()
            if gapped:
                gap_at = torch.full((B,), self.anchor, dtype=torch.long)
                mean, std = self.model.prefill(x, self.cache, slots, gap_at)
            else:
                mean, std = self.model.prefill(x, self.cache, slots)
        mean, std = mean[:, -1].double().numpy(), std[:, -1].double().numpy()
        kept = np.arange(max(0, n - self.n_ctx), n)  # the history ring: the last n_ctx samples
        for i, s in enumerate(streams):
            s.history[kept % self.n_ctx] = w[i, kept]
            s.prefix[:min(n, self.anchor)] = w[i, :self.anchor]
            s.n_seen, s.pos, s.gapped = n, window.shape[1], gapped
        return [Estimate(k=n - 1, x_hat=mean[i], x_std=std[i]) for i in range(B)]

    # --- a stream's state as plain data (snapshots; model swaps) --------------------------
    def state_of(self, s: MetaStream) -> dict:
        """What :meth:`restore_states` needs to bring a fresh stream (of this engine or of
        another with the same window scheme) to exactly where ``s`` is: the raw samples of
        its window (its kept prefix and its latest ``min(n_seen, n_ctx)`` samples) and the
        scheme's counters. Never the KV cache: it is rebuilt from the window by the model
        that serves it. Copies, so ``s`` may step on."""
        return {"n_ctx": self.n_ctx, "anchor": self.anchor, "n_seen": s.n_seen, "pos": s.pos,
                "gapped": s.gapped, "prefix": s.prefix[:min(s.n_seen, self.anchor)].copy(),
                "recent": s.recent(min(s.n_seen, self.n_ctx))}

    def check_state(self, state: dict) -> None:
        """``ValueError`` saying why ``state`` cannot continue on this engine."""
        if (state["n_ctx"], state["anchor"]) != (self.n_ctx, self.anchor):
            raise ValueError(f"the window scheme differs: the state's n_ctx {state['n_ctx']}, "
                             f"anchor {state['anchor']}; this model's {self.n_ctx}, "
                             f"{self.anchor}")
        n, pos, gapped = int(state["n_seen"]), int(state["pos"]), bool(state["gapped"])
        recent, prefix = np.asarray(state["recent"]), np.asarray(state["prefix"])
        ok = (n >= 0 and recent.shape == (min(n, self.n_ctx), self.n_in)
              and prefix.shape == (min(n, self.anchor), self.n_in)
              and gapped == (n > self.n_ctx and self.anchor > 0)
              and pos == (self.anchor if gapped else 0) + self.latest_in_window(n)
              and np.isfinite(recent).all() and np.isfinite(prefix).all())
        if not ok:
            raise ValueError(f"inconsistent meta-filter state (n_seen {n}, pos {pos}, gapped "
                             f"{gapped}, {len(recent)} recent samples)")

    def window_of(self, state: dict) -> np.ndarray:
        """The raw samples (pos, nu + ny) whose keys and values the cache holds for ``state``."""
        pos, recent = int(state["pos"]), np.asarray(state["recent"], dtype=np.float64)
        if state["gapped"]:
            return np.concatenate([state["prefix"], recent[len(recent) - (pos - self.anchor):]])
        return recent[len(recent) - pos:]

    def restore_states(self, streams: list[MetaStream], states: list[dict],
                       chunk: int = 64) -> None:
        """Bring fresh, open streams to the given states (:meth:`state_of`), rebuilding
        their caches from their windows in batched ``prefill`` calls (streams whose windows
        have the same length and gap share a call). Raises ``ValueError`` before changing
        anything if a state does not fit this engine."""
        if len(streams) != len(states):
            raise ValueError("one state per stream")
        for s, st in zip(streams, states, strict=True):
            if not s.open or s.n_seen:
                raise ValueError("restore_states takes fresh, open streams")
            self.check_state(st)
        groups: dict[tuple[int, bool], list[int]] = {}
        for i, st in enumerate(states):
            if st["n_seen"]:
                groups.setdefault((int(st["pos"]), bool(st["gapped"])), []).append(i)
        with torch.inference_mode():
            for (_, gapped), members in groups.items():
                for c in range(0, len(members), chunk):
                    rows = members[c:c + chunk]
                    w = torch.from_numpy(np.stack([self.window_of(states[i]) for i in rows]))
                    slots = torch.tensor([streams[i].slot for i in rows])
                    if gapped:
                        gap_at = torch.full((len(rows),), self.anchor, dtype=torch.long)
                        self.model.prefill(w.float(), self.cache, slots, gap_at)
                    else:
                        self.model.prefill(w.float(), self.cache, slots)
        for s, st in zip(streams, states, strict=True):
            n, recent = int(st["n_seen"]), np.asarray(st["recent"], dtype=np.float64)
            s.history[np.arange(n - len(recent), n) % self.n_ctx] = recent
            s.prefix[:len(st["prefix"])] = st["prefix"]
            s.n_seen, s.pos, s.gapped = n, int(st["pos"]), bool(st["gapped"])

    def step_many(self, streams: list[MetaStream], u: np.ndarray, y: np.ndarray) -> list:
        """Advance each stream by one sample in one batched call.

        u (B, nu), y (B, ny); streams distinct and open. Result i is the stream's
        :class:`Estimate`, or the exception for that stream (``ValueError`` for a non-finite
        sample or a closed stream, ``FloatingPointError`` for a non-finite estimate); a
        stream with an exception is left exactly as it was. Arrays of the wrong shape raise
        ``ValueError`` for the whole call.
        """
        n = len(streams)
        if n > 1 and len({id(s) for s in streams}) != n:
            raise ValueError("step_many takes each stream at most once per call")
        u = np.asarray(u, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if u.shape != (n, self.n_u) or y.shape != (n, self.n_y):
            raise ValueError(f"expected u of shape ({n}, {self.n_u}) and y of shape "
                             f"({n}, {self.n_y}) "
                             f"(a sample is u of length {self.n_u} and y of length "
                             f"{self.n_y}), got {u.shape} "
                             f"and {y.shape}")
        tokens = np.concatenate([u, y], axis=1)  # (B, nu + ny) raw
        finite = np.isfinite(tokens).all(axis=1)
        results: list = [None] * n
        extend, refill = [], []
        for i, s in enumerate(streams):
            if not s.open:
                results[i] = ValueError("stream is closed")
            elif not finite[i]:
                results[i] = ValueError("u and y must be finite numbers")
            else:
                (refill if s.pos == self.n_ctx else extend).append(i)
        extend.sort(key=lambda i: streams[i].slot)  # consecutive slots: one view of the cache
        with torch.inference_mode():
            if len(extend) == 1:
                s = streams[extend[0]]
                self._lone_w_np[0] = tokens[extend[0]]
                if self._step_one:
                    mean, std = self._lone.step_one(self._lone_w, self.cache, s.slot, s.pos,
                                                    s.gapped)
                else:
                    self._lone_where_np[:] = (s.slot, s.pos, s.gapped)
                    mean, std = self._lone.step(self._lone_w, self.cache,
                                                *self._lone_where_args)
                self._commit(streams, extend, tokens, mean, std, results, new_pos=None)
            elif extend:
                # One conversion for slot, position and gap flag (a step is ~150 small
                # operations, so each conversion saved shows).
                where = torch.from_numpy(np.array([(streams[i].slot, streams[i].pos,
                                                    streams[i].gapped) for i in extend]))
                w = torch.from_numpy(tokens[extend].astype(np.float32))
                if self.anchor:
                    mean, std = self.model.step(w, self.cache, where[:, 0], where[:, 1],
                                                where[:, 2])
                else:
                    mean, std = self.model.step(w, self.cache, where[:, 0], where[:, 1])
                self._commit(streams, extend, tokens, mean, std, results, new_pos=None)
            if refill:
                # Rebuild: prefix, gap, the latest samples (previous ones + the new one).
                slots = torch.from_numpy(np.array([streams[i].slot for i in refill]))
                latest = np.stack([np.vstack([streams[i].recent(self.keep - 1), tokens[i]])
                                   for i in refill])  # (R, keep, nu + ny)
                if self.rebuild_from_prefix:  # the prefix's keys stay where they are
                    mean, std = self.model.extend(torch.from_numpy(latest).float(), self.cache,
                                                  slots, self.anchor, True)
                elif self.anchor:
                    w = np.concatenate([np.stack([streams[i].prefix for i in refill]), latest],
                                       axis=1)
                    gap_at = torch.full((len(refill),), self.anchor, dtype=torch.long)
                    mean, std = self.model.prefill(torch.from_numpy(w).float(), self.cache,
                                                   slots, gap_at)
                else:
                    mean, std = self.model.prefill(torch.from_numpy(latest).float(), self.cache,
                                                   slots)
                self._commit(streams, refill, tokens, mean[:, -1], std[:, -1], results,
                             new_pos=self.anchor + self.keep)
        return results

    def _commit(self, streams, rows, tokens, mean, std, results, new_pos) -> None:
        # numpy, not torch, for these few numbers: a torch op's dispatch costs more than the
        # arithmetic, and a one-stream step is mostly such overhead.
        mean, std = mean.numpy().astype(np.float64), std.numpy().astype(np.float64)
        # One test per row: a sum of float32 values cannot overflow in float64, so it is
        # finite exactly when every value is.
        ok = np.isfinite(mean.sum(axis=1) + std.sum(axis=1)).tolist()
        for j, i in enumerate(rows):
            s = streams[i]
            if not ok[j]:
                # Not committed: pos and history stay, so the slot data written is never read.
                results[i] = FloatingPointError(f"non-finite estimate at k={s.n_seen}")
                continue
            s.history[s.n_seen % self.n_ctx] = tokens[i]
            if s.n_seen < self.anchor:
                s.prefix[s.n_seen] = tokens[i]
            if new_pos is not None:
                s.pos, s.gapped = new_pos, self.anchor > 0
            else:
                s.pos += 1
            results[i] = Estimate(k=s.n_seen, x_hat=mean[j], x_std=std[j])
            s.n_seen += 1

    def forward(self, w: np.ndarray, gap_at: int | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """The model on whole windows w (B, T, nu + ny) raw, T <= n_ctx -> x_hat, x_std
        (B, T, nx).

        gap_at: the windows have a gap before this position (see the window scheme)."""
        w = torch.from_numpy(np.asarray(w, dtype=np.float64)).float()
        with torch.inference_mode():
            if gap_at is None:
                mean, std = self.model(w)
            else:
                mean, std = self.model(w, torch.full((len(w),), gap_at, dtype=torch.long))
        return mean.double().numpy(), std.double().numpy()


def load_meta_filter(path: str | os.PathLike = DEFAULT_MODEL, **kwargs) -> MetaFilterEngine:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"meta-filter model not found: {path} (train one with "
                                "`python -m training.train` or set EVAP_MODEL)")
    return MetaFilterEngine(path, **kwargs)


class MetaFilter:
    """One stream of an engine as a StreamingFilter (the service's and evaluation's path)."""

    name = "meta_filter"

    def __init__(self, engine: MetaFilterEngine):
        self.engine = engine
        self.stream = engine.open()

    def step(self, u, y) -> Estimate:
        result = self.engine.step_many([self.stream], np.reshape(u, (1, -1)),
                                       np.reshape(y, (1, -1)))[0]
        if isinstance(result, Exception):
            raise result
        return result

    def reset(self) -> None:
        self.engine.reset(self.stream)

    def close(self) -> None:
        self.engine.close(self.stream)


class FullWindowMetaFilter:
    """The paper's deployment (Remark 1): at every k, ``forward`` on samples
    ``max(0, k - n_ctx + 1)..k``. Exact but O(n_ctx) work per sample: the reference."""

    name = "meta_filter_full_window"

    def __init__(self, engine: MetaFilterEngine):
        self.engine = engine
        self.reset()

    def reset(self) -> None:
        self.buf = np.zeros((2 * self.engine.n_ctx, self.engine.n_in))  # amortised sliding
        self.n = 0  # samples in buf
        self.k = 0

    def step(self, u, y) -> Estimate:
        w = _check_sample(u, y, self.engine.n_u, self.engine.n_y)
        if self.n == len(self.buf):
            keep = self.engine.n_ctx - 1
            self.buf[:keep] = self.buf[self.n - keep:self.n]
            self.n = keep
        self.buf[self.n] = w
        window = self.buf[max(0, self.n + 1 - self.engine.n_ctx):self.n + 1]
        mean, std = self.engine.forward(window[None])
        if not (np.isfinite(mean[0, -1]).all() and np.isfinite(std[0, -1]).all()):
            raise FloatingPointError(f"non-finite estimate at k={self.k}")
        self.n += 1
        self.k += 1
        return Estimate(k=self.k - 1, x_hat=mean[0, -1], x_std=std[0, -1])

    def close(self) -> None:
        pass
