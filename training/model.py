"""The meta-filter: a GPT-2-style decoder that reads (u, y) and returns x_hat[k|k] (SPEC 3).

Token k is the raw sample ``(u1[k], u2[k], y[k])``, normalised with constants stored in the
model. A causal decoder (pre-LayerNorm blocks, GELU MLP, learned absolute positions) maps
tokens 0..k to the estimate at k, so one pass over a window gives the filter's estimate at
every position. Two heads sit on the final features:

* the state head gives the normalised estimate. With ``y_skip`` the measured state is
  estimated as ``y + correction`` (in normalised units y and P2 share one scale), so the
  network starts from the measurement and only learns to denoise it;
* the variance head gives a per-state log-variance. It reads *detached* features and is
  trained by a Gaussian NLL on the detached error, so it cannot spoil the mean.

Estimates are physical by construction: the state head's linear output ``t`` (raw units)
goes through a link into the state's range, ``lo + (hi - lo) * sigmoid(.)`` for a bounded
state and ``lo + softplus(.)`` for a state bounded below, each with slope 1 at the class
mean (softplus is exactly the identity above 20 kPa), so the estimate stays inside
``0 < X2 <= 100``, ``P2 > 0`` for any input. Normalised inputs are clamped to +/-100 class
standard deviations, so no finite input can make the network overflow.

Besides ``forward`` (a whole window), the exported module has an incremental path with an
explicit KV cache shared by many streams: ``prefill`` encodes a window into cache slots
and ``step`` appends one sample per stream (streams of different lengths in one call).
The loss is kept out of the module so that it exports to TorchScript as it is.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class ModelConfig:
    n_layer: int = 12
    n_head: int = 4
    d_model: int = 128
    n_ctx: int = 500
    n_u: int = 2
    n_y: int = 1
    n_x: int = 2
    measured_state: int = 1  # index in x of the state that y measures (P2)
    y_skip: bool = True  # estimate the measured state as y + learned correction
    # The measurement skips as (state i, output j, sign): y_j's normalised value onto state
    # i's (classes whose outputs measure states directly, ``PlantClass.direct_measurements``).
    # None: the one skip (measured_state, y0, +1) of the evaporator's models.
    skip_links: tuple | None = None
    dropout: float = 0.0  # data is endless: no dropout by default
    # Streaming window (see filters.meta): once a stream outgrows n_ctx, its first
    # ``anchor`` samples stay in the window and the latest samples follow them, marked by the
    # gap embedding. The start of a stream is what pins the hidden state down (the transient
    # from x0 near x_s); a window of recent samples alone forgets it. 0 = no kept prefix.
    anchor: int = 0
    # Physical range of each state, (low, high), high None = unbounded: estimates are mapped
    # into it by construction (see ``MetaFilter._physical``). None: a plain linear head.
    x_bounds: tuple | None = ((0.0, 100.0), (0.0, None))  # 0 < X2 <= 100, P2 > 0 (SPEC 1.6)
    # Auxiliary head: predicts the instance's normalised parameters (training only; unused
    # by the exported methods). 0 = none.
    n_aux: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(anchor=125),  # 12 layers, 4 heads, d = 128: about 2.4M parameters
    "cpu": ModelConfig(n_layer=4, n_head=4, d_model=64, anchor=125),
    "tiny": ModelConfig(n_layer=2, n_head=2, d_model=16, n_ctx=64, anchor=16),  # tests
}


class StepGELU(nn.Module):
    """GELU in its exact (erf) form, written as elementwise ops, for the streaming step. The
    same function as ``F.gelu``; in the TorchScript step of one token it measured faster than
    the fused CPU kernel on this project's machine, where per-op overhead dominates. Its
    constants are 0-dim tensors (frozen into the exported graph), not Python numbers: an op
    with a Python number first converts it into a tensor (an extra ``_to_copy``), which made
    ``x * 0.5`` cost 2.2 us against 0.9 us for ``c_half * x`` (one thread, measured here).
    Buffers outside the state dict: checkpoints do not carry them."""

    def __init__(self):
        super().__init__()
        self.register_buffer("c_half", torch.tensor(0.5), persistent=False)
        self.register_buffer("c_rsqrt2", torch.tensor(0.7071067811865476), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # constant first: ``x * c`` still converted c in the frozen graph, ``c * x`` did not
        return x * (self.c_half + self.c_half * torch.erf(self.c_rsqrt2 * x))


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        assert cfg.d_model % cfg.n_head == 0
        self.n_head = cfg.n_head
        self.d_head = cfg.d_model // cfg.n_head
        self.d_model = cfg.d_model
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.dropout = cfg.dropout
        self.scale = 1.0 / math.sqrt(self.d_head)

    def _heads(self, x: torch.Tensor):
        B, T, C = x.shape
        q, k, v = self.qkv(x).split(C, dim=2)
        q = q.view(B, T, self.n_head, self.d_head).transpose(1, 2)  # (B, H, T, dh)
        k = k.view(B, T, self.n_head, self.d_head).transpose(1, 2)
        v = v.view(B, T, self.n_head, self.d_head).transpose(1, 2)
        return q, k, v

    def forward(self, x: torch.Tensor):
        """x (B, T, d) -> (B, T, d), and this layer's keys and values (B, H, T, dh)."""
        B, T, C = x.shape
        q, k, v = self._heads(x)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=True)
        return self.proj(y.transpose(1, 2).reshape(B, T, C)), k, v

    def step(self, x: torch.Tensor, cache: torch.Tensor, slots: torch.Tensor,
             pos: torch.Tensor, rows: torch.Tensor, runs: list[tuple[int, int, int, int]],
             masks: list[torch.Tensor | None]) -> torch.Tensor:
        """One new token per stream.

        x (B, d); cache (2, S, H, n_ctx, dh): this layer's keys and values of every stream;
        the new ones are written in place at ``[:, slots, :, pos]``, that is at ``rows``
        (B * 2 * H,) of the cache seen as (2 * S * H * n_ctx, dh). slots, pos (B,) long.
        ``runs`` (see ``MetaFilter._runs``): rows ``r0:r1`` hold the streams of slots
        ``s0:s0 + r1 - r0`` and read their first n_keys positions; ``masks`` the additive key
        mask of each run (None: every row reads all n_keys). A run's keys and values are a
        strided view of the cache, never a copy: a step reads each stream's cache once, where
        it lies.
        """
        B, C = x.shape
        qkv = self.qkv(x).to(cache.dtype)  # (B, 3C); a no-op for a float32 cache
        q = qkv[:, :C].view(B, self.n_head, 1, self.d_head)  # (B, H, 1, dh)
        kv_new = qkv[:, C:].view(B, 2, self.n_head, self.d_head)
        if B == 1:  # a lone stream: write through a view, no index kernel
            cache[:, runs[0][2], :, runs[0][3] - 1] = kv_new[0]
        else:  # one contiguous index_copy_ (an index_put_ on a permuted view is far slower)
            cache.view(-1, self.d_head).index_copy_(0, rows, kv_new.reshape(-1, self.d_head))
        if len(runs) == 1:  # the common case: the rows are one run of consecutive slots
            s0, n_keys = runs[0][2], runs[0][3]
            kv = cache[:, s0:s0 + B, :, :n_keys]  # (2, B, H, n_keys, dh), a view
            y = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=masks[0])
        else:
            ys: list[torch.Tensor] = []
            for i, (r0, r1, s0, n_keys) in enumerate(runs):
                kv = cache[:, s0:s0 + r1 - r0, :, :n_keys]
                ys.append(F.scaled_dot_product_attention(q[r0:r1], kv[0], kv[1],
                                                         attn_mask=masks[i]))
            y = torch.cat(ys, dim=0)  # (B, H, 1, dh)
        return self.proj(y.reshape(B, C).to(x.dtype))

    def step_one(self, x: torch.Tensor, cache: torch.Tensor, slot: int,
                 pos: int) -> torch.Tensor:
        """``step`` for one stream, its place given as plain ints: x (1, d), writes the new
        key and value at ``[:, slot, :, pos]`` and attends to positions 0..pos of the slot."""
        # Views taken with select/narrow, one op per dimension that changes (an indexing
        # expression adds a slice op per ``:``): a lone stream's step is mostly per-op
        # overhead. Attention stays 4-d: 3-d inputs took SDPA's slower generic path (29 us
        # against 13 us a layer, measured here).
        C = self.d_model
        qkv = self.qkv(x).to(cache.dtype)[0]  # (3C,)
        q = qkv.narrow(0, 0, C).view(1, self.n_head, 1, self.d_head)
        cache.select(1, slot).select(2, pos).copy_(
            qkv.narrow(0, C, 2 * C).view(2, self.n_head, self.d_head))
        kv = cache.narrow(1, slot, 1).narrow(3, 0, pos + 1)  # (2, 1, H, pos + 1, dh), a view
        y = F.scaled_dot_product_attention(q, kv[0], kv[1])
        return self.proj(y.reshape(1, C).to(x.dtype))

    def extend(self, x: torch.Tensor, cache: torch.Tensor, slots: torch.Tensor,
               slot_list: list[int], start: int, mask: torch.Tensor) -> torch.Tensor:
        """T new tokens per stream at positions start..start+T-1, after the keys and values
        the cache already holds at 0..start-1 of each slot.

        x (B, T, d); cache (2, S, H, n_ctx, dh) as in ``step``; slots (B,) long, and the
        same as a list; mask (T, start + T) additive: token i attends to positions
        0..start+i. What ``forward`` computes for those positions of the whole window,
        without recomputing the first ``start``.
        """
        B, T, C = x.shape
        q, k, v = self._heads(x)  # (B, H, T, dh)
        n = start + T
        cache[:, :, :, start:n].index_copy_(1, slots, torch.stack([k, v]).to(cache.dtype))
        # (2, B, H, n, dh): the slots' keys and values, stacked from views (index_select
        # on this 5-d cache measured several times slower: a rebuild's only copy)
        kv = torch.stack([cache[:, s, :, :n] for s in slot_list], dim=1)
        y = F.scaled_dot_product_attention(q.to(cache.dtype), kv[0], kv[1], attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, T, C).to(x.dtype))


class MLP(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.fc = nn.Linear(cfg.d_model, 4 * cfg.d_model)
        self.proj = nn.Linear(4 * cfg.d_model, cfg.d_model)
        self.drop = nn.Dropout(cfg.dropout)
        self.step_gelu = StepGELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.proj(F.gelu(self.fc(x))))

    def step(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.step_gelu(self.fc(x)))  # eval only: no dropout


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.d_model)
        self.mlp = MLP(cfg)

    def forward(self, x: torch.Tensor):
        a, k, v = self.attn(self.ln_1(x))
        x = x + a
        return x + self.mlp(self.ln_2(x)), k, v

    def step(self, x: torch.Tensor, cache: torch.Tensor, slots: torch.Tensor,
             pos: torch.Tensor, rows: torch.Tensor, runs: list[tuple[int, int, int, int]],
             masks: list[torch.Tensor | None]) -> torch.Tensor:
        x = x + self.attn.step(self.ln_1(x), cache, slots, pos, rows, runs, masks)
        return x + self.mlp.step(self.ln_2(x))

    def step_one(self, x: torch.Tensor, cache: torch.Tensor, slot: int,
                 pos: int) -> torch.Tensor:
        x = x + self.attn.step_one(self.ln_1(x), cache, slot, pos)
        return x + self.mlp.step(self.ln_2(x))

    def extend(self, x: torch.Tensor, cache: torch.Tensor, slots: torch.Tensor,
               slot_list: list[int], start: int, mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn.extend(self.ln_1(x), cache, slots, slot_list, start, mask)
        return x + self.mlp(self.ln_2(x))


class MetaFilter(nn.Module):
    """Raw windows in, raw estimates and standard deviations out.

    Normalisation constants (buffers, set by the trainer before training): ``in_mean``,
    ``in_std`` (3,) for ``(u1, u2, y)`` and ``x_mean``, ``x_std`` (2,) for the state.
    With ``y_skip`` the trainer gives y the scale of the measured state.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_layer = cfg.n_layer
        self.n_head = cfg.n_head
        self.d_head = cfg.d_model // cfg.n_head
        self.n_ctx = cfg.n_ctx
        self.n_x = cfg.n_x
        n_in = cfg.n_u + cfg.n_y
        self.wte = nn.Linear(n_in, cfg.d_model)
        self.wpe = nn.Embedding(cfg.n_ctx, cfg.d_model)
        # Added to every token that follows a gap (the samples after the kept prefix).
        self.wge = nn.Parameter(torch.zeros(cfg.d_model))
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, cfg.n_x)
        if cfg.n_aux > 0:
            self.param_head = nn.Linear(cfg.d_model, cfg.n_aux)
        self.var_head = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_model), nn.GELU(),
                                      nn.Linear(cfg.d_model, cfg.n_x))
        self.step_gelu = StepGELU()  # the variance head's GELU in the streaming step
        self.register_buffer("in_mean", torch.zeros(n_in))
        self.register_buffer("in_std", torch.ones(n_in))
        self.register_buffer("x_mean", torch.zeros(cfg.n_x))
        self.register_buffer("x_std", torch.ones(cfg.n_x))
        skip = torch.zeros(cfg.n_x, n_in)  # maps the normalised y onto the measured states
        if cfg.y_skip:
            links = cfg.skip_links if cfg.skip_links is not None else [(cfg.measured_state, 0, 1)]
            for i, j, sign in links:
                skip[int(i), cfg.n_u + int(j)] = float(sign)
        self.register_buffer("skip", skip)
        # The links into the physical range (their slopes are set with the normalisation).
        self.physical = cfg.x_bounds is not None
        bounds = cfg.x_bounds or [(0.0, None)] * cfg.n_x
        self.register_buffer("x_lo", torch.tensor([float(b[0]) for b in bounds]))
        self.register_buffer("x_span", torch.tensor([0.0 if b[1] is None else b[1] - b[0]
                                                     for b in bounds]))
        self.register_buffer("link_c0", torch.zeros(cfg.n_x))
        self.register_buffer("link_c1", torch.ones(cfg.n_x))
        self._init_weights()

    def _init_weights(self) -> None:
        for name, p in self.named_parameters():
            if p.dim() >= 2:
                std = 0.02 / math.sqrt(2 * self.n_layer) if name.endswith("proj.weight") else 0.02
                nn.init.normal_(p, 0.0, std)
            elif name.endswith("bias"):
                nn.init.zeros_(p)
        nn.init.zeros_(self.head.weight)  # start from the mean state (and y for P2)
        nn.init.normal_(self.wge, 0.0, 0.02)  # the scale of the position embedding

    def set_links(self) -> None:
        """Slopes of the bounded links: the estimate equals the linear head's output, with
        slope 1, at the class mean ``x_mean`` (call after setting the normalisation)."""
        with torch.no_grad():
            span = self.x_span.clamp(min=1e-6)
            p = ((self.x_mean - self.x_lo) / span).clamp(1e-3, 1 - 1e-3)
            self.link_c0.copy_(torch.log(p / (1 - p)))
            self.link_c1.copy_(1.0 / (span * p * (1 - p)))

    # -- normalised core (used by the trainer) ---------------------------------------------
    def normalise(self, w: torch.Tensor) -> torch.Tensor:
        # beyond 100 class stds an input says nothing more; clamped, no finite input overflows
        return ((w - self.in_mean) / self.in_std).clamp(-100.0, 100.0)

    def _physical(self, t: torch.Tensor) -> torch.Tensor:
        """Linear raw estimates t (..., n_x) -> estimates inside each state's range."""
        if not self.physical:
            return t
        # pre-activations bounded at +/-30: sigmoid(-30) and softplus(-30) are > 0 in fp32
        a = (self.link_c0 + self.link_c1 * (t - self.x_mean)).clamp(-30.0, 30.0)
        bounded = self.x_lo + self.x_span * torch.sigmoid(a)
        below = self.x_lo + F.softplus((t - self.x_lo).clamp(min=-30.0))
        return torch.where(self.x_span > 0, bounded, below)

    def _outputs(self, h: torch.Tensor, z: torch.Tensor, streaming: bool = False):
        """Features h (..., d), normalised tokens z (..., 3) -> raw estimate (in the states'
        physical range) and normalised log-variance (..., n_x).

        ``streaming``: the same heads with the GELU of the streaming step (no autograd)."""
        h = self.ln_f(h)
        t = (self.head(h) + z @ self.skip.t()) * self.x_std + self.x_mean
        if streaming:
            v = self.var_head[2](self.step_gelu(self.var_head[0](h)))
        else:
            v = self.var_head(h.detach())
        return self._physical(t), v.clamp(-12.0, 8.0)

    @torch.jit.unused
    def forward_train(self, z: torch.Tensor, gap_at: torch.Tensor | None = None):
        """z (B, T, 3) normalised, T <= n_ctx -> normalised mean and log-variance (B, T, n_x)
        and the auxiliary parameter head's output (B, T, n_aux) (None without one). Training
        only.

        gap_at (B,) long, optional: window b has a gap before position gap_at[b] (samples
        from there on are not contiguous with the ones before); T or more means no gap."""
        h, _ = self._encode(z, False, gap_at)
        x_hat, log_var = self._outputs(h, z)
        aux = self.param_head(self.ln_f(h)) if hasattr(self, "param_head") else None
        return (x_hat - self.x_mean) / self.x_std, log_var, aux

    def _encode(self, z: torch.Tensor, keep_kv: bool, gap_at: torch.Tensor | None):
        """Final-layer features (B, T, d) and, if asked, each layer's keys and values
        (2, B, H, T, dh), in the cache layout."""
        B, T, _ = z.shape
        t = torch.arange(T, device=z.device)
        h = self.wte(z) + self.wpe(t)  # (B, T, d)
        if gap_at is not None:
            after = (t[None, :] >= gap_at[:, None]).to(h.dtype)  # (B, T)
            h = h + after[:, :, None] * self.wge
        kv: list[torch.Tensor] = []
        for block in self.blocks:
            h, k, v = block(h)
            if keep_kv:
                kv.append(torch.stack([k, v]))
        return h, kv

    def _std(self, log_var: torch.Tensor) -> torch.Tensor:
        # sqrt(exp(.)) rather than exp(0.5 * .): no Python number to convert (see StepGELU);
        # log_var is clamped to [-12, 8], so exp cannot overflow
        return torch.exp(log_var).sqrt() * self.x_std

    # -- raw interface (exported) ----------------------------------------------------------
    def forward(self, w: torch.Tensor, gap_at: torch.Tensor | None = None):
        """w (B, T, 3) raw ``(u1, u2, y)``, T <= n_ctx -> x_hat, x_std (B, T, n_x) raw.

        Position t of the output is the estimate from samples 0..t of the window. gap_at
        (B,) long, optional: see ``forward_train``.
        """
        z = self.normalise(w)
        h, _ = self._encode(z, False, gap_at)
        x_hat, log_var = self._outputs(h, z)
        return x_hat, self._std(log_var)

    @torch.jit.export
    def cache_layout(self) -> str:
        """The dimensions of ``new_cache``'s tensor, in order (engines check it: models
        exported before this layout had (layer, slot, pos, kv, head, dh))."""
        return "layer,kv,slot,head,pos,dh"

    @torch.jit.export
    def new_cache(self, n_slots: int, bf16: bool = False) -> torch.Tensor:
        """An empty KV cache for ``n_slots`` streams: (n_layer, 2, n_slots, H, n_ctx, dh).

        Each stream's keys (and values) of one layer and head are contiguous along the
        positions, and consecutive slots follow each other, so the streams of consecutive
        slots are read by ``step`` as one strided view.

        ``bf16``: keys and values kept in bfloat16 (half the bytes a step reads; the query
        and the attention run in bfloat16, everything else in float32). Estimates then
        differ from ``forward``'s by the rounding of the keys and values."""
        dtype = torch.bfloat16 if bf16 else self.in_mean.dtype
        return torch.zeros(self.n_layer, 2, n_slots, self.n_head, self.n_ctx, self.d_head,
                           dtype=dtype, device=self.in_mean.device)

    @torch.jit.export
    def prefill(self, w: torch.Tensor, cache: torch.Tensor, slots: torch.Tensor,
                gap_at: torch.Tensor | None = None):
        """Encode windows w (B, T, 3) raw into positions 0..T-1 of ``slots``' cache.

        Returns the estimates at every position, as ``forward(w, gap_at)`` does: (B, T, n_x)
        twice.
        """
        z = self.normalise(w)
        T = z.shape[1]
        h, kv = self._encode(z, True, gap_at)
        for layer in range(self.n_layer):
            cache[layer, :, :, :, :T].index_copy_(1, slots, kv[layer].to(cache.dtype))
        x_hat, log_var = self._outputs(h, z)
        return x_hat, self._std(log_var)

    @torch.jit.export
    def step_one(self, w: torch.Tensor, cache: torch.Tensor, slot: int, pos: int,
                 after_gap: bool = False):
        """``step`` for one stream (w (1, 3) raw), with its slot, position and gap flag as
        plain ints: the same arithmetic without the batched step's bookkeeping (runs,
        masks, index tensors), which is much of a lone stream's cost. Returns x_hat, x_std
        (1, n_x)."""
        z = self.normalise(w)
        h = self.wte(z) + self.wpe.weight[pos]
        if after_gap:
            h = h + self.wge
        for layer, block in enumerate(self.blocks):
            h = block.step_one(h, cache[layer], slot, pos)
        x_hat, log_var = self._outputs(h, z, True)
        return x_hat, self._std(log_var)

    @torch.jit.export
    def extend(self, w: torch.Tensor, cache: torch.Tensor, slots: torch.Tensor, start: int,
               after_gap: bool = False):
        """Encode windows' continuations w (B, T, 3) raw into positions start..start+T-1 of
        ``slots``' cache, whose positions 0..start-1 must hold the keys and values of the
        same windows' first ``start`` samples (written by ``prefill``, ``step`` or an
        earlier ``extend``). ``after_gap``: the T samples follow a gap (as ``gap_at =
        start`` in ``forward``).

        Returns the estimates at positions start..start+T-1 (B, T, n_x) twice: those of
        ``forward`` on the whole window, without re-encoding its first ``start`` samples
        (a window rebuild keeps the stream's first samples, whose keys never change).
        """
        z = self.normalise(w)
        T = z.shape[1]
        if start < 0 or start + T > self.n_ctx:
            raise ValueError(f"positions {start}..{start + T - 1} do not fit n_ctx {self.n_ctx}")
        h = self.wte(z) + self.wpe(torch.arange(start, start + T, device=z.device))
        if after_gap:
            h = h + self.wge
        keys = torch.arange(start + T, device=z.device)
        mask = torch.zeros(T, start + T, dtype=cache.dtype, device=z.device).masked_fill(
            keys[None, :] > keys[start:, None], float("-inf"))  # causal, shifted by start
        slot_list: list[int] = slots.tolist()
        for layer, block in enumerate(self.blocks):
            h = block.extend(h, cache[layer], slots, slot_list, start, mask)
        x_hat, log_var = self._outputs(h, z)
        return x_hat, self._std(log_var)

    def _runs(self, slots: list[int], pos: list[int]):
        """Split a step's rows into runs of consecutive slots: ``(r0, r1, s0, n_keys)`` for
        rows r0..r1-1 in slots s0.. (in row order), n_keys the longest window of the run."""
        runs: list[tuple[int, int, int, int]] = []
        r0 = 0
        for r in range(1, len(slots) + 1):
            if r == len(slots) or slots[r] != slots[r - 1] + 1:
                runs.append((r0, r, slots[r0], max(pos[r0:r]) + 1))
                r0 = r
        return runs

    def _layout(self, cache: torch.Tensor, slots: torch.Tensor, pos: torch.Tensor,
                dtype: torch.dtype):
        """Where a step reads and writes the cache, worked out once for every layer: the
        runs of consecutive slots, their key masks and the rows of the new keys and values
        (see ``CausalSelfAttention.step``)."""
        if pos.shape[0] == 1:  # a lone stream: no mask, written through a view
            no_mask: list[torch.Tensor | None] = [None]
            return [(0, 1, int(slots[0]), int(pos[0]) + 1)], no_mask, pos
        pos_l: list[int] = pos.tolist()
        slots_l: list[int] = slots.tolist()
        runs = self._runs(slots_l, pos_l)
        # Additive key masks: a run whose rows' windows differ in length hides, from each
        # row, the positions past its own.
        masks: list[torch.Tensor | None] = []
        far: torch.Tensor | None = None
        for r0, r1, _, n_keys in runs:
            if min(pos_l[r0:r1]) + 1 == n_keys:
                masks.append(None)
                continue
            if far is None:
                keys = torch.arange(max(pos_l) + 1, device=pos.device)
                far = torch.zeros(pos.shape[0], 1, 1, keys.shape[0], dtype=dtype,
                                  device=pos.device).masked_fill(
                    (keys[None, :] > pos[:, None])[:, None, None], float("-inf"))
            masks.append(far[r0:r1, :, :, :n_keys])
        return runs, masks, self._cache_rows(cache, slots, pos)

    def _cache_rows(self, cache: torch.Tensor, slots: torch.Tensor, pos: torch.Tensor):
        """Where the new keys and values of (slot, pos) go in one layer's cache seen as rows
        of dh: (B * 2 * H,), ordered as (stream, key|value, head), the order of qkv."""
        S, H, N = cache.shape[2], self.n_head, self.n_ctx
        kv = torch.arange(2, device=pos.device)[None, :, None]
        head = torch.arange(H, device=pos.device)[None, None, :]
        return (((kv * S + slots[:, None, None]) * H + head) * N + pos[:, None, None]).reshape(-1)

    @torch.jit.export
    def step(self, w: torch.Tensor, cache: torch.Tensor, slots: torch.Tensor, pos: torch.Tensor,
             after_gap: torch.Tensor | None = None):
        """Append one raw sample w (B, 3) per stream at position ``pos`` (B,) of its slot.

        Stream b attends to positions 0..pos[b] of its slot ``slots[b]``, which must hold
        that stream's earlier samples (pos[b] < n_ctx); slots are distinct. after_gap (B,)
        bool, optional: the sample follows a gap in its window (as ``gap_at <= pos`` in
        ``forward``). Returns x_hat, x_std (B, n_x).

        Any slots are valid; the step is fastest when rows are sorted by slot and the slots
        are consecutive (one strided view of the cache per layer, see ``_runs``).
        """
        z = self.normalise(w)  # (B, 3)
        h = self.wte(z) + self.wpe(pos)  # (B, d)
        if after_gap is not None:
            h = h + after_gap.to(h.dtype)[:, None] * self.wge
        runs, masks, rows = self._layout(cache, slots, pos, cache.dtype)
        for layer, block in enumerate(self.blocks):
            h = block.step(h, cache[layer], slots, pos, rows, runs, masks)
        x_hat, log_var = self._outputs(h, z, True)
        return x_hat, self._std(log_var)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
