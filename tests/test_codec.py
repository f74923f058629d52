"""The codec's shortcuts give what their plain versions give: the text of an estimate on Zenoh
is ``json.dumps`` of its payload exactly, and a samples body parses to what the tagged union
of the two bodies makes of it (or fails with its error)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from filters.base import Estimate
from service.core.errors import EvapError, from_validation
from service.wire.codec import _SAMPLES, estimate_payload, parse_samples, x_hat_payload


def test_an_estimates_zenoh_text_is_json_dumps_of_its_payload():
    rng = np.random.default_rng(41)
    ids = ["3f2a", 'a"b\\c', "é✓", "tenant.x-y_1", "\x07"]
    for i in range(3000):
        nx = int(rng.integers(1, 7))
        x = rng.normal(0.0, 10.0 ** rng.integers(-12, 12), nx)
        if i % 10 == 0:  # JSON spells these NaN, Infinity, -Infinity
            x[int(rng.integers(nx))] = rng.choice([np.nan, np.inf, -np.inf])
        est = Estimate(int(rng.integers(0, 2**40)), x, np.abs(rng.normal(0.0, 1.0, nx)),
                       in_support=(None, True, False)[i % 3],
                       gap_periods=None if i % 2 else int(rng.integers(1, 10**6)))
        extra = None if i % 5 else {"replica": "r2", "epoch": int(rng.integers(100))}
        sid = ids[i % len(ids)]
        want = json.dumps({**estimate_payload(sid, "ekf_augmented", est, "quadruple_tank"),
                           **(extra or {})})
        assert x_hat_payload(sid, est, "ekf_augmented", extra, "quadruple_tank") == want


BODIES = [
    b'{"u": [191.7, 215.9], "y": [49.7]}',
    b'{"u": [1, 2], "y": [3], "t": 12.5, "plant": "evaporator", "backend": "ekf"}',
    b'{"samples": [{"u": [1, 2], "y": [3]}, {"u": [4, 5], "y": [6], "t": 1}]}',
    b'{"samples": [{"u": [1, 2], "y": [3]}], "plant": "quadruple_tank"}',
    b'{"sampl\\u0065s": [{"u": [1, 2], "y": [3]}]}',  # the key "samples", escaped
    b'{"u": [1, 2], "y": [3], "plant": "samples"}',  # the word, not the key
    b'{"u": [1, "2"], "y": [3]}',
    b'{"u": [NaN], "y": [3]}',
    b'{"u": [1e400], "y": [3]}',
    b'{"u": [true], "y": [3]}',
    b'{"u": [], "y": [3]}',
    b'{"u": [1], "y": [3], "z": 1}',
    b'{"samples": []}',
    b'{"samples": [{"u": [1], "y": [2], "plant": "evaporator"}]}',
    b'{"samples": [{"u": [1], "y": [2]}], "u": [1]}',
    b'[]',
    b'"samples"',
    b'{"u": [1], "y": [2]',
]


@pytest.mark.parametrize("raw", BODIES)
def test_a_body_parses_as_the_tagged_union_parses_it(raw):
    try:
        body = _SAMPLES.validate_json(raw)
    except ValidationError as exc:  # the union refuses it: so does parse_samples, saying why
        want = from_validation(exc.errors())
        with pytest.raises(EvapError) as got:
            parse_samples(raw)
        assert (got.value.kind, got.value.detail) == (want.kind, want.detail)
        return
    samples = body.samples if hasattr(body, "samples") else [body]
    try:
        got = parse_samples(raw)
    except EvapError as err:  # refused after the union (a batch's per-sample tags)
        assert hasattr(body, "samples") and "once, beside 'samples'" in err.detail
        return
    np.testing.assert_array_equal(got.U, np.array([s.u for s in samples], dtype=np.float64))
    np.testing.assert_array_equal(got.Y, np.array([s.y for s in samples], dtype=np.float64))
    assert got.U.dtype == got.Y.dtype == np.float64
    assert got.batch == hasattr(body, "samples")
    assert (got.plant, got.backend) == (body.plant, body.backend)
    if all(s.t is None for s in samples):
        assert got.t is None
    else:
        np.testing.assert_array_equal(got.t, [np.nan if s.t is None else s.t for s in samples])
