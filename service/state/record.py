"""A session's state as plain data, and its encoding for a store.

A :class:`SessionRecord` holds what a session needs to continue: its id, tenant, backend and
parameters, ``k``, times and counters, the last estimate, the ring of its last samples and
estimates (what the dashboard plots) and its filter's snapshot (``Backend.snapshot``: numbers
and numpy arrays). :func:`encode` turns it into a JSON header and one blob of the arrays' raw
bytes (float64 stays bit for bit); :func:`decode` checks every length and shape on the way
back and raises :class:`RecordError` saying what is wrong.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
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
    ring: np.ndarray  # (m, 8) the last samples and estimates, oldest first
    filter: dict[str, Any]  # the backend's snapshot of the filter
    snapshot_at: float  # Unix time the state was copied
    model_digest: str | None = None  # the model that served it (meta_filter)
    tenant: str | None = None
    extra: dict = field(default_factory=dict)  # room for later fields (kept, not read)


# dtype -> its name: ``dtype.name`` is computed anew at each call (about 6 us, measured), and
# a snapshot round encodes a few arrays per session for a thousand sessions, in a thread that
# holds the GIL the event loop needs meanwhile.
_DTYPE_NAMES = {np.dtype(name): name for name in DTYPES}
_PLAIN = (str, float, int, type(None))  # bool is an int


def _pack(value: Any, blobs: list[bytes], offset: list[int]) -> Any:
    """``value`` with every numpy array replaced by a descriptor of its bytes in the blob."""
    if type(value) in _PLAIN or isinstance(value, bool):
        return value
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
    if not (isinstance(ring, np.ndarray) and ring.ndim == 2 and ring.shape[1] == 8):
        raise RecordError(f"session {session_id!r}: its ring is not an (m, 8) array")
    return SessionRecord(session_id=session_id, backend=backend, k=int(k),
                         params=v["params"], created_at=float(v["created_at"]),
                         last_seen_at=float(v["last_seen_at"]),
                         n_outside_support=int(v["n_outside_support"]), last=v["last"],
                         ring=ring, filter=v["filter"], snapshot_at=float(snapshot_at),
                         model_digest=model_digest, tenant=tenant, extra=v["extra"])
