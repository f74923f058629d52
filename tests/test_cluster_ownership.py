"""Rendezvous ownership (service.cluster.ownership) against an independent computation and
the statistics a uniform hash must show; seeded session ids."""

from __future__ import annotations

import hashlib
import random

import pytest
from scipy import stats

from service.cluster.ownership import check_replica_id, owner, ranking, score

REPLICAS = [f"r{i}" for i in range(7)]


def session_ids(n: int, seed: int) -> list[str]:
    rng = random.Random(seed)
    return [f"{rng.getrandbits(128):032x}" for _ in range(n)]  # like uuid4().hex


def weight(sid: str, rid: str) -> int:
    """The documented score, written again from the docstring: the first 8 bytes of
    BLAKE2b-512 (OpenSSL's blake2b512) of "sid/rid", read big-endian."""
    return int(hashlib.new("blake2b512", f"{sid}/{rid}".encode()).hexdigest()[:16], 16)


@pytest.mark.parametrize("n", [1, 2, 3, 7])
def test_owner_is_the_argmax_of_the_weights(n):
    replicas = REPLICAS[:n]
    for sid in session_ids(200, seed=n):
        weights = [weight(sid, r) for r in replicas]
        assert owner(sid, replicas) == replicas[weights.index(max(weights))]
        assert score(sid, replicas[0]) == weights[0]
        by_weight = sorted(zip(weights, replicas, strict=True), reverse=True)
        assert ranking(sid, replicas) == [r for _, r in by_weight]


def test_owner_depends_on_the_set_only():
    rng = random.Random(1)
    for sid in session_ids(100, seed=2):
        shuffled = REPLICAS[:]
        rng.shuffle(shuffled)
        assert owner(sid, shuffled) == owner(sid, REPLICAS) == owner(sid, set(REPLICAS))
    assert owner("s", []) is None


@pytest.mark.parametrize("n", [2, 3, 5])
def test_removing_a_replica_moves_only_its_sessions(n):
    replicas = REPLICAS[:n]
    gone = replicas[-1]
    rest = replicas[:-1]
    moved = 0
    for sid in session_ids(2000, seed=10 + n):
        before, after = owner(sid, replicas), owner(sid, rest)
        if before == gone:
            moved += 1
            assert after == ranking(sid, replicas)[1]  # its runner-up takes it
        else:
            assert after == before
    assert moved > 0


@pytest.mark.parametrize("n", [1, 2, 4])
def test_adding_a_replica_takes_about_one_in_n_plus_one(n):
    replicas, new = REPLICAS[:n], REPLICAS[n]
    sids = session_ids(6000, seed=20 + n)
    taken = 0
    for sid in sids:
        before, after = owner(sid, replicas), owner(sid, replicas + [new])
        assert after in (before, new)  # nothing moves between old replicas
        taken += after == new
    # Binomial(6000, 1/(n+1)) if the hash is uniform; seeded, so this is not a flaky bound.
    assert stats.binomtest(taken, len(sids), 1 / (n + 1)).pvalue > 1e-3, taken


@pytest.mark.parametrize("n", [2, 3, 5, 7])
def test_sessions_are_balanced(n):
    replicas = REPLICAS[:n]
    sids = session_ids(7000, seed=30 + n)
    counts = [0] * n
    for sid in sids:
        counts[replicas.index(owner(sid, replicas))] += 1
    assert stats.chisquare(counts).pvalue > 1e-3, counts


@pytest.mark.parametrize("rid", ["a", "replica-1", "r.2_b", "A" * 64])
def test_valid_replica_ids(rid):
    assert check_replica_id(rid) == rid


@pytest.mark.parametrize("rid", ["", "-a", "a/b", "a*", "a$b", "**", "é", "A" * 65, "a b"])
def test_invalid_replica_ids_say_what_is_valid(rid):
    with pytest.raises(ValueError, match="EVAP_REPLICA_ID"):
        check_replica_id(rid)
