"""A session's state as plain data, and its encoding for a store.

A :class:`SessionRecord` holds what a session needs to continue: its id, tenant, plant
class, backend and parameters, ``k``, times and counters, the last estimate, the ring of its
last samples and estimates (what the dashboard plots) and its filter's snapshot
(``Backend.snapshot``: numbers and numpy arrays). :func:`encode` turns it into a JSON header
and one blob of the arrays' raw bytes (float64 stays bit for bit); :func:`decode` checks
every length and shape on the way back and raises :class:`RecordError` saying what is wrong.

Most of a record is rows of samples: the ring (what the dashboard plots) and, for the
meta-filter, its window of raw samples, one row per sample, the newest at ``k``. Between two
snapshots a session gains a few rows and keeps the others as they were, so a store may keep
those arrays as rows keyed by ``k`` and write only the new ones: :func:`split` takes them out
of a record (:class:`Rows`), :func:`join` puts them back, checking that every row is there.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

SCHEMA_VERSION = 1  # of the records and of the stores' layout; a newer one is refused
DTYPES = ("float64", "float32", "int64", "bool")


class RecordError(ValueError):
    """A stored record that cannot be read back (corrupt, truncated, of another layout)."""


@dataclass
class SessionRecord:
    session_id: str
    backend: str
    k: int
    params: np.ndarray | None
    created_at: float
    last_seen_at: float
    n_outside_support: int
    last: dict | None  # the last estimate: k, x_hat, x_std (arrays), in_support
    ring: np.ndarray  # (m, columns) the last samples and estimates, oldest first
    filter: dict[str, Any]  # the backend's snapshot of the filter
    snapshot_at: float  # Unix time the state was copied
    model_digest: str | None = None  # the model that served it (meta_filter)
    tenant: str | None = None
    extra: dict = field(default_factory=dict)  # room for later fields (kept, not read)
    plant: str = "evaporator"  # its class (records from before classes: the evaporator's)


# dtype -> its name: ``dtype.name`` is computed anew at each call (about 6 us, measured), and
# a snapshot round encodes a few arrays per session for a thousand sessions, in a thread that
# holds the GIL the event loop needs meanwhile.
_DTYPE_NAMES = {np.dtype(name): name for name in DTYPES}
_PLAIN = frozenset((str, float, int, bool, type(None)))  # by exact type: a subclass is packed


def _pack(value: Any, blobs: list[bytes], offset: list[int]) -> Any:
    """``value`` with every numpy array replaced by a descriptor of its bytes in the blob."""
    t = type(value)
    if t in _PLAIN:
        return value
    if t is dict:  # plain values inline: a call per value is most of the encoding's time
        return {k if type(k) is str else str(k):
                v if type(v) in _PLAIN else _pack(v, blobs, offset) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        name = _DTYPE_NAMES.get(a.dtype)
        if name is None:
            raise TypeError(f"cannot store an array of dtype {a.dtype}")
        raw = a.tobytes()
        desc = {"$a": [name, list(a.shape), offset[0], len(raw)]}
        blobs.append(raw)
        offset[0] += len(raw)
        return desc
    if isinstance(value, dict):
        return {str(k): _pack(v, blobs, offset) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_pack(v, blobs, offset) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def _unpack(value: Any, blob: bytes) -> Any:
    if isinstance(value, dict):
        if set(value) == {"$a"}:
            try:
                dtype, shape, start, n = value["$a"]
                if dtype not in DTYPES:
                    raise RecordError(f"an array of dtype {dtype!r}")
                if not (start >= 0 and start + n <= len(blob)):
                    raise RecordError("an array runs past the end of the record (truncated)")
                dt = np.dtype(dtype)
                a = np.frombuffer(blob, dtype=dt, count=n // dt.itemsize, offset=start)
                if a.size != int(np.prod(shape)):
                    raise RecordError(f"an array of {a.size} values for shape {shape}")
                return a.reshape(shape).copy()
            except (TypeError, ValueError) as exc:
                if isinstance(exc, RecordError):
                    raise
                raise RecordError(f"a malformed array in the record: {exc}") from None
        return {k: _unpack(v, blob) for k, v in value.items()}
    if isinstance(value, list):
        return [_unpack(v, blob) for v in value]
    return value


_FIELDS = ("params", "created_at", "last_seen_at", "n_outside_support", "last", "ring",
           "filter", "extra")


def encode(rec: SessionRecord) -> tuple[str, bytes]:
    """The record's header (JSON) and blob (the arrays' bytes, in order)."""
    blobs: list[bytes] = []
    offset = [0]
    header = _pack({f: getattr(rec, f) for f in _FIELDS}, blobs, offset)
    header["schema"] = SCHEMA_VERSION
    header["plant"] = rec.plant
    return json.dumps(header, separators=(",", ":")), b"".join(blobs)


def decode(session_id: str, tenant: str | None, backend: str, k: int, snapshot_at: float,
           model_digest: str | None, header: str, blob: bytes) -> SessionRecord:
    """The record of one stored row; :class:`RecordError` saying what is wrong."""
    try:
        h = json.loads(header)
    except (TypeError, ValueError) as exc:
        raise RecordError(f"session {session_id!r}: its header is not JSON ({exc})") from None
    if not isinstance(h, dict) or not all(f in h for f in _FIELDS):
        raise RecordError(f"session {session_id!r}: its header lacks fields")
    if h.get("schema") != SCHEMA_VERSION:
        raise RecordError(f"session {session_id!r}: record schema {h.get('schema')}, this "
                          f"service reads {SCHEMA_VERSION}")
    try:
        v = _unpack(h, bytes(blob))
    except RecordError as exc:
        raise RecordError(f"session {session_id!r}: {exc}") from None
    ring = v["ring"]
    if not (isinstance(ring, np.ndarray) and ring.ndim == 2 and ring.shape[1] >= 4):
        raise RecordError(f"session {session_id!r}: its ring is not an (m, columns) array")
    plant = h.get("plant", "evaporator")
    if not isinstance(plant, str):
        raise RecordError(f"session {session_id!r}: its plant class is not a name")
    return SessionRecord(session_id=session_id, backend=backend, k=int(k),
                         params=v["params"], created_at=float(v["created_at"]),
                         last_seen_at=float(v["last_seen_at"]),
                         n_outside_support=int(v["n_outside_support"]), last=v["last"],
                         ring=ring, filter=v["filter"], snapshot_at=float(snapshot_at),
                         model_digest=model_digest, tenant=tenant, extra=v["extra"],
                         plant=plant)


# --- rows: the arrays that grow by one row per sample ----------------------------------------
# The paths in the record: the ring, and the meta-filter's window of raw samples
# (MetaFilterEngine.state_of's "recent"); their columns are the class's. Each ends at the
# record's k: its row j is sample k - len + 1 + j, and a row never changes once the sample is
# applied.
ROLLING = ("ring", "filter.recent")


@dataclass
class Rows:
    """The rolling arrays of one record: ``arrays[i]`` (the path and columns of
    ``layout[i]``) holds samples ``k - len + 1 .. k``."""

    layout: list[tuple[str, int, int]]  # (path, columns, rows) per array taken out
    arrays: list[np.ndarray]
    k: int  # the record's: the newest sample of every array

    def __len__(self) -> int:
        return max((n for _, _, n in self.layout), default=0)

    def first_k(self) -> dict[str, int]:
        """Per array, the oldest sample it holds."""
        return {path: self.k - n + 1 for path, _, n in self.layout}

    def block(self, start: int) -> np.ndarray:
        """Samples ``start .. k`` as rows of every array's columns side by side (an array
        that does not reach back to a sample leaves NaN in its columns): ``(k - start + 1,
        sum of columns)`` float64."""
        if all(start >= self.k - n + 1 for _, _, n in self.layout):  # the usual: new rows
            return np.concatenate([a[start - (self.k - n + 1):]
                                   for (_, _, n), a in zip(self.layout, self.arrays, strict=True)],
                                  axis=1)
        out = np.full((self.k - start + 1, sum(c for _, c, _ in self.layout)), np.nan)
        c = 0
        for (_, cols, n), a in zip(self.layout, self.arrays, strict=True):
            lo = max(start, self.k - n + 1)  # its oldest sample in the block
            if lo <= self.k:
                out[lo - start:, c:c + cols] = a[lo - (self.k - n + 1):]
            c += cols
        return out


def _get(rec: SessionRecord, path: str) -> Any:
    if path == "ring":
        return rec.ring
    key = path.split(".", 1)[1]
    return rec.filter.get(key) if isinstance(rec.filter, dict) else None


def split(rec: SessionRecord) -> tuple[SessionRecord, Rows]:
    """The record without its rolling arrays (each left with 0 rows) and those arrays. An
    array that is not 2-D float64 of its columns stays in the record."""
    layout, parts, taken = [], [], {}
    for path in ROLLING:
        a = _get(rec, path)
        if isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 2 \
                and a.shape[1] >= 1:
            cols = a.shape[1]
            layout.append((path, cols, len(a)))
            parts.append(a)
            taken[path] = np.zeros((0, cols))
    base = copy.copy(rec)  # (dataclasses.replace costs 10 us: it runs __init__ again)
    base.ring = taken.get("ring", rec.ring)
    if "filter.recent" in taken:
        base.filter = {**rec.filter, "recent": taken["filter.recent"]}
    return base, Rows(layout, parts, rec.k)


def parse_layout(session_id: str, layout: Any) -> list[tuple[str, int, int]]:
    """A stored :attr:`Rows.layout` as ``(path, columns, rows)`` tuples; :class:`RecordError`
    if it is not a list of such triples."""
    try:
        return [(str(p), int(c), int(n)) for p, c, n in layout]
    except (TypeError, ValueError):
        raise RecordError(f"session {session_id!r}: its row layout is malformed") from None


def join(base: SessionRecord, layout: list, ks: np.ndarray, block: np.ndarray) -> SessionRecord:
    """``base`` with its rolling arrays back from the stored rows (``ks``: their samples,
    ascending; ``block``: the rows). :class:`RecordError` if a row it needs is missing."""
    sid = base.session_id
    layout = parse_layout(sid, layout)
    if any(p not in ROLLING or c < 1 or n < 0 for p, c, n in layout) or \
            block.shape[1] != sum(c for _, c, _ in layout):
        raise RecordError(f"session {sid!r}: its row layout {layout} is not this service's")
    n = max((n for _, _, n in layout), default=0)
    need = np.arange(base.k - n + 1, base.k + 1)
    have = ks[max(0, len(ks) - n):] if n else ks[:0]
    if len(have) != n or not np.array_equal(have, need):
        raise RecordError(f"session {sid!r}: rows of its samples {need[0] if n else 0}.."
                          f"{base.k} are missing (truncated)")
    rows = block[len(block) - n:]
    filter_ = dict(base.filter) if isinstance(base.filter, dict) else base.filter
    ring, c = base.ring, 0
    for path, cols, m in layout:
        a = rows[n - m:, c:c + cols].copy()
        c += cols
        if path == "ring":
            ring = a
        elif isinstance(filter_, dict):
            filter_[path.split(".", 1)[1]] = a
    return replace(base, ring=ring, filter=filter_)
