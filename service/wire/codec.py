"""The codec: samples parsed from bytes, estimates and sessions written as JSON objects.

One sample parser for every way in (the REST route, the fast path, Zenoh payloads): a body
``{"u": [...], "y": [...]}`` or ``{"samples": [...]}`` is parsed and validated in one pass
by pydantic-core (strict, finite numbers: :mod:`service.wire.schemas`), and a bad one raises
the core's :class:`~service.core.errors.EvapError` naming the field. One builder for each
body that leaves the service: an estimate as REST answers it, the estimate's event (Zenoh
``evap/<id>/x_hat`` and ``/sessions/{id}/events`` carry the same object), a session as
created, read and listed.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated, NamedTuple

import numpy as np
from pydantic import Discriminator, Tag, TypeAdapter, ValidationError

from filters.base import Estimate
from service.core.errors import BatchTooLargeError, InvalidInputError, from_validation
from service.wire.schemas import Sample, SampleBatch

if TYPE_CHECKING:
    from service.core.session import Session


def _which(v: object) -> str:
    return "batch" if isinstance(v, dict) and "samples" in v else "sample"


SamplesBody = Annotated[
    Annotated[Sample, Tag("sample")] | Annotated[SampleBatch, Tag("batch")],
    Discriminator(_which),
]
_SAMPLES = TypeAdapter(SamplesBody)
# The discriminator is a Python callable: the tagged union parses the JSON into Python objects
# first, then validates them. One adapter per body parses the bytes directly, 0.6x the time;
# it is tried first, chosen by a byte test, and the tagged union decides whenever it fails,
# so that what is accepted and every error are the tagged union's (a body that passes one
# adapter is of that tag: extra keys are forbidden, and a batch requires "samples").
_SAMPLE, _BATCH = TypeAdapter(Sample), TypeAdapter(SampleBatch)


class Samples(NamedTuple):
    U: np.ndarray  # (n, nu)
    Y: np.ndarray  # (n, ny)
    batch: bool  # the body was {"samples": [...]}
    plant: str | None  # the class it names, if any (Zenoh: of the session it creates)
    backend: str | None  # the backend it names, if any
    t: np.ndarray | None = None  # (n,) source times [s], NaN where a sample has none


def parse_samples(raw: bytes, max_samples: int | None = None) -> Samples:
    """A samples body -> ``U`` (n, nu), ``Y`` (n, ny), whether it was a batch and the class
    and backend it names; raises :class:`MalformedJSONError` (not JSON) or
    :class:`InvalidInputError` (naming the field). Every sample of a batch has the same
    lengths; whether they are the session's class's is the store's to check.

    With ``max_samples``, a batch of more is refused (:class:`BatchTooLargeError`) before any
    sample is built: a body of n samples holds n + 1 objects, and no key or value of a legal
    one holds a brace, so counting braces bounds the work by what is legal."""
    if max_samples is not None and raw.count(b"{") - 1 > max_samples:
        raise BatchTooLargeError(f"{raw.count(b'{') - 1} samples in one request; at most "
                                 f"{max_samples} (EVAP_MAX_BATCH_SAMPLES)")
    try:
        body = (_BATCH if b'"samples"' in raw else _SAMPLE).validate_json(raw)
    except ValidationError:
        try:
            body = _SAMPLES.validate_json(raw)
        except ValidationError as exc:
            raise from_validation(exc.errors()) from None
    if isinstance(body, Sample):  # the common case, one sample: no lists of lists
        t = None if body.t is None else np.array([body.t])
        return Samples(np.array(body.u)[None], np.array(body.y)[None], False, body.plant,
                       body.backend, t)
    samples = body.samples
    _same_lengths(samples)
    tagged = [i for i, s in enumerate(samples) if s.plant is not None or s.backend is not None]
    if tagged:
        raise InvalidInputError(f"samples[{tagged[0]}]: a batch names its plant and "
                                "backend once, beside 'samples', not per sample")
    t = None
    if any(s.t is not None for s in samples):
        t = np.array([np.nan if s.t is None else s.t for s in samples])
    return Samples(np.array([s.u for s in samples]), np.array([s.y for s in samples]), True,
                   body.plant, body.backend, t)


def _same_lengths(samples: list) -> None:
    nu, ny = len(samples[0].u), len(samples[0].y)
    for i, s in enumerate(samples):
        for key, n, first in (("u", len(s.u), nu), ("y", len(s.y), ny)):
            if n != first:
                raise InvalidInputError(f"samples[{i}].{key}: {n} values, samples[0].{key} "
                                        f"has {first}: a batch's samples are of one session")


def estimate_dict(est: Estimate) -> dict:
    """An estimate as the REST API answers it; ``in_support`` only where the backend says."""
    out = {"k": est.k, "x_hat": est.x_hat.tolist(), "x_std": est.x_std.tolist()}
    if est.in_support is not None:
        out["in_support"] = est.in_support
    if est.gap_periods is not None:
        out["gap_periods"] = est.gap_periods
    return out


def estimate_payload(session_id: str, backend: str, est: Estimate, plant: str) -> dict:
    """The JSON of one estimate on Zenoh (``evap/<id>/x_hat``) and on ``/sessions/{id}/events``:
    one builder, so the two streams carry the same object."""
    return {"session_id": session_id, **estimate_dict(est), "backend": backend, "plant": plant}


def x_hat_payload(sid: str, est: Estimate, backend: str, extra: dict | None,
                  plant: str) -> str:
    """:func:`estimate_payload` as Zenoh text, ``json.dumps`` of it exactly; a replica adds its
    id and epoch (SPEC 9). Written out here rather than by ``json.dumps`` of a dict: the
    publisher thread holds the GIL while it builds the text, and this takes half as long."""
    x_hat = ", ".join(map(repr, est.x_hat.tolist()))
    x_std = ", ".join(map(repr, est.x_std.tolist()))
    if extra is not None or "n" in x_hat or "n" in x_std:  # nan, inf: JSON spells them
        body = estimate_payload(sid, backend, est, plant)  # otherwise (and extra: rare)
        return json.dumps(body if extra is None else {**body, **extra})
    more = ""
    if est.in_support is not None:
        more = ', "in_support": true' if est.in_support else ', "in_support": false'
    if est.gap_periods is not None:
        more += f', "gap_periods": {int(est.gap_periods)}'
    return (f'{{"session_id": {_string(sid)}, "k": {int(est.k)}, "x_hat": [{x_hat}], '
            f'"x_std": [{x_std}]{more}, "backend": {_string(backend)}, '
            f'"plant": {_string(plant)}}}')


_string = json.encoder.encode_basestring_ascii  # what json.dumps writes a str as


def session_created(s: Session) -> dict:
    """What ``POST /sessions`` answers: the session's id, class, backend, parameters and
    ``k``."""
    out = {"session_id": s.id, "plant": s.backend.plant.name, "backend": s.backend.name,
           "params": s.backend.params_dict(s.params), "k": s.k}
    if s.backend.n_ctx is not None:
        out["n_ctx"] = s.backend.n_ctx
    return out


def session_info(s: Session) -> dict:
    """``GET /sessions/{id}``: the session as created, its times, queue and last estimate,
    its input support and model (``meta_filter``), and whether it was restored."""
    out = {**session_created(s), "created_at": s.created_at,
           "last_seen_at": s.last_seen_at, "pending": s.pending,
           "estimate": None if s.last is None else estimate_dict(s.last)}
    support = s.backend.input_support
    if support is not None:
        out["input_support"] = support.as_dict()
        out["n_outside_support"] = s.n_outside_support
    model = s.backend.model_of(s.filter)
    if model is not None:
        out["model"] = model
    if s.t_last is not None:
        out["gaps"] = {"count": s.gaps, "periods_missed": s.periods_missed, "t_last": s.t_last}
    if s.restored is not None:
        out["restored_at_k"] = s.restored["at_k"]
        out["restored"] = s.restored
    return out


def session_summary(s: Session, now: float) -> dict:
    """One row of the dashboard's session list (``now``: ``time.monotonic()``)."""
    out = {"session_id": s.id, "plant": s.backend.plant.name, "backend": s.backend.name,
           "k": s.k, "samples_per_s": round(s.rate.rate(now), 3),
           "estimate": None if s.last is None else estimate_dict(s.last)}
    if s.backend.input_support is not None:
        out["n_outside_support"] = s.n_outside_support
    return out
