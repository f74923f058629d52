"""The experiment-set format (SPEC 4) and ``python -m training.dataset`` (SPEC 5)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from plants import evaporator as plant
from plants import registry
from training.io import load_experiments, save_experiments
from training.simulate import sample_instances

ROOT = Path(__file__).resolve().parents[1]
ARRAYS = ("u", "y", "x", "x_noiseless", "params")


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "training.dataset", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def hand_built(N: int = 3, T: int = 7, seed: int = 0) -> dict:
    """A set in the SPEC 4 format made without our simulator (random numbers of the
    right shapes; physics does not matter to the format)."""
    rng = np.random.default_rng(seed)
    return {
        "u": rng.uniform(150, 230, (N, T, 2)), "y": rng.normal(50, 2, (N, T, 1)),
        "x": rng.uniform(10, 40, (N, T, 2)), "x_noiseless": rng.uniform(10, 40, (N, T, 2)),
        "params": np.array(plant.NOMINAL) * rng.uniform(0.8, 1.2, (N, 19)),
        "param_names": np.array(plant.PARAM_NAMES), "Ts": np.float64(1.0),
    }


def write_npz(path: Path, arrays: dict) -> Path:
    with open(path, "wb") as f:
        np.savez(f, **arrays)  # allow_pickle defaults to True on save: object arrays go in
    return path


@pytest.fixture(scope="module")
def cli_set(tmp_path_factory) -> tuple[Path, dict]:
    """100 instances written by the CLI (enough that some candidates were rejected)."""
    out = tmp_path_factory.mktemp("ds") / "s.npz"
    res = run_cli("--n", "100", "--T", "200", "--seed", "11", "--out", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    return out, json.loads(res.stdout.strip().splitlines()[-1])


def test_cli_set_equals_sample_instances(cli_set):
    path, summary = cli_set
    got = load_experiments(path)
    ref = sample_instances(100, 200, torch.Generator().manual_seed(11))
    for key in ARRAYS:
        assert got[key].dtype == np.float64
        np.testing.assert_array_equal(got[key], ref[key].numpy(), err_msg=key)
    assert tuple(got["param_names"]) == plant.PARAM_NAMES
    assert got["Ts"].shape == () and float(got["Ts"]) == plant.TS
    assert summary["n"] == 100 and summary["T"] == 200
    assert summary["n_rejected"] == ref["n_rejected"]
    assert summary["rejected_fraction"] == pytest.approx(
        ref["n_rejected"] / (100 + ref["n_rejected"]), abs=1e-4)


def test_cli_chunks_are_consecutive_calls_on_one_generator(tmp_path):
    out = tmp_path / "c.npz"
    res = run_cli("--n", "5", "--T", "30", "--seed", "4", "--chunk", "2", "--out", str(out))
    assert res.returncode == 0, res.stderr
    gen = torch.Generator().manual_seed(4)
    parts = [sample_instances(m, 30, gen) for m in (2, 2, 1)]
    got = load_experiments(out)
    for key in ARRAYS:
        np.testing.assert_array_equal(got[key], torch.cat([p[key] for p in parts]).numpy())


def test_no_saved_instance_leaves_the_physical_range(cli_set):
    path, summary = cli_set
    assert summary["n_rejected"] > 0  # the rule had something to reject in this draw
    d = load_experiments(path)
    for key in ("x", "x_noiseless"):
        X2, P2 = d[key][..., 0], d[key][..., 1]
        assert (X2 > 0).all() and (X2 <= 100).all() and (P2 > 0).all(), key


def test_help_explains_every_flag():
    res = run_cli("--help")
    assert res.returncode == 0
    for flag in ("--n", "--T", "--seed", "--out", "--device", "--chunk", "--quiet"):
        assert flag in res.stdout


@pytest.mark.parametrize("args", [["--n", "0", "--seed", "1"], ["--n", "3", "--seed", "1",
                                                                "--T", "0"]])
def test_cli_rejects_bad_sizes(tmp_path, args):
    res = run_cli(*args, "--out", str(tmp_path / "x.npz"))
    assert res.returncode == 2 and "must be >= 1" in res.stderr
    assert not (tmp_path / "x.npz").exists()


def test_save_load_round_trip(tmp_path):
    sets = sample_instances(4, 25, torch.Generator().manual_seed(2))
    sets.pop("n_rejected")
    save_experiments(tmp_path / "r.npz", sets)  # tensors in, defaults for names and Ts
    got = load_experiments(tmp_path / "r.npz")
    assert set(got) == {*ARRAYS, "param_names", "Ts", "plant", "plant_fingerprint"}
    assert str(got["plant"]) == "evaporator"  # the file names its class (SPEC 11.2)
    assert str(got["plant_fingerprint"]) == registry.builtin("evaporator").fingerprint
    for key in ARRAYS:
        np.testing.assert_array_equal(got[key], sets[key].numpy())
    raw = np.load(tmp_path / "r.npz", allow_pickle=False)  # what another reader sees
    assert raw["param_names"].dtype.kind == "U" and raw["Ts"].shape == ()


def test_a_set_made_elsewhere_loads(tmp_path):
    ref = hand_built()
    other = dict(ref)
    other["u"] = ref["u"].astype(np.float32)  # other dtypes are read as float64
    other["y"] = ref["y"][..., 0]  # (N, T): the single output without its axis
    other["notes"] = np.array("made by hand")  # extra keys are ignored
    got = load_experiments(write_npz(tmp_path / "h.npz", other))
    np.testing.assert_array_equal(got["u"], ref["u"].astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(got["y"], ref["y"])
    for key in ("x", "x_noiseless", "params"):
        np.testing.assert_array_equal(got[key], ref[key])
    assert got["u"].dtype == np.float64 and "notes" not in got


def _drop(d, key):
    d.pop(key)


def _set(key, value):
    return lambda d, _: d.__setitem__(key, value(d) if callable(value) else value)


def _poke(key, index, value):
    def f(d, _):
        d[key] = d[key].copy()
        d[key][index] = value
    return f


@pytest.mark.parametrize("change, message", [
    (lambda d, _: _drop(d, "x_noiseless"), "missing key(s) 'x_noiseless'"),
    (lambda d, _: _drop(d, "param_names"), "missing key(s) 'param_names'"),
    (_set("u", lambda d: d["u"][..., :1]), "'u' has shape (3, 7, 1); expected (3, 7, 2)"),
    (_set("x", lambda d: d["x"][:, :5]), "'x' has shape (3, 5, 2); expected (3, 7, 2)"),
    (_set("params", lambda d: d["params"][:, :18]), "'params' has shape (3, 18)"),
    (_set("y", lambda d: d["y"][:2]), "'y' has shape (2, 7, 1); expected (3, 7, 1)"),
    (_poke("x", (1, 4, 0), np.nan), "'x' has 1 non-finite value(s) (first at index (1, 4, 0)"),
    (_poke("y", (2, 0, 0), np.inf), "'y' has 1 non-finite value(s)"),
    (_poke("params", (0, 10), -1.0), "instance 0 has UA2 = -1.0"),
    (_set("param_names", np.array(plant.PARAM_NAMES, dtype=object)), "object array"),
    (_set("x", lambda d: d["x"].astype(object)), "object array"),
    (_set("u", lambda d: d["u"].astype(str)), "'u' has dtype <U"),
    (_set("param_names", np.array(plant.PARAM_NAMES[::-1])), "in that order"),
    (_set("Ts", np.float64(0.0)), "'Ts'"),
    (_set("Ts", np.array([1.0, 2.0])), "'Ts'"),
])
def test_malformed_sets_are_refused_with_a_clear_message(tmp_path, change, message):
    d = hand_built()
    change(d, None)
    with pytest.raises(ValueError) as err:
        load_experiments(write_npz(tmp_path / "bad.npz", d))
    assert message in str(err.value)
    assert "bad.npz" in str(err.value)  # names the file


def test_not_an_npz_is_refused(tmp_path):
    (tmp_path / "t.npz").write_text("u,y\n1,2\n")
    with pytest.raises(ValueError, match="not a readable .npz archive"):
        load_experiments(tmp_path / "t.npz")
    np.save(tmp_path / "a.npy", np.zeros(3))
    with pytest.raises(ValueError, match="single .npy array"):
        load_experiments(tmp_path / "a.npy")


def test_save_refuses_what_load_would_refuse(tmp_path):
    d = hand_built()
    d["x"] = d["x"][:, :3]
    with pytest.raises(ValueError, match="'x' has shape"):
        save_experiments(tmp_path / "s.npz", d)
    assert not (tmp_path / "s.npz").exists()
