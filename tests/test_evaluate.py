"""``training.evaluate``: metrics against an independent recomputation, the outputs of SPEC 5."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from filters.ekf import EKF, AugmentedEKF
from training import evaluate as ev
from training.io import load_experiments, save_experiments
from training.simulate import sample_instances

ROOT = Path(__file__).resolve().parents[1]
EKFS = ("ekf_oracle", "ekf_augmented", "ekf_nominal")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def make_set(path: Path, n: int, T: int, seed: int) -> Path:
    sets = sample_instances(n, T, torch.Generator().manual_seed(seed))
    sets.pop("n_rejected")
    save_experiments(path, sets)
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """3 instances, T = 60, the three EKFs: (set, metrics, estimates, timings, out dir)."""
    tmp = tmp_path_factory.mktemp("ev")
    path = make_set(tmp / "s.npz", 3, 60, seed=21)
    metrics = ev.evaluate(path, tmp / "r", EKFS, progress=False)
    est = dict(np.load(tmp / "r" / "estimates.npz", allow_pickle=False))
    timings = dict(np.load(tmp / "r" / "timings.npz", allow_pickle=False))
    return load_experiments(path), metrics, est, timings, tmp / "r"


def rmse_loop(target: np.ndarray, x_hat: np.ndarray, j: int, k0: int = 0,
              k1: int | None = None) -> float:
    """RMSE of state j over all instances and samples k0..k1-1, as plain Python sums."""
    sq = [(float(a) - float(b)) ** 2 for row_t, row_h in zip(target, x_hat, strict=True)
          for a, b in zip(row_t[k0:k1, j], row_h[k0:k1, j], strict=True)]
    return math.sqrt(sum(sq) / len(sq))


def test_rmse_before_and_after_200_on_a_longer_stream(tmp_path):
    path = make_set(tmp_path / "s.npz", 2, 260, seed=22)
    m = ev.evaluate(path, tmp_path / "r", ["ekf_nominal"], progress=False, figures=False)
    m = m["backends"]["ekf_nominal"]
    data = load_experiments(path)
    x_hat = np.load(tmp_path / "r" / "estimates.npz")["ekf_nominal"]
    for j in range(2):
        assert m["rmse_first200"]["x"][j] == pytest.approx(
            rmse_loop(data["x"], x_hat, j, 0, 200), rel=1e-12)
        assert m["rmse_after200"]["x"][j] == pytest.approx(
            rmse_loop(data["x"], x_hat, j, 200), rel=1e-12)


@pytest.mark.parametrize("backend", EKFS)
def test_metrics_equal_an_independent_recomputation(tiny, backend):
    data, metrics, est, timings, _ = tiny
    m = metrics["backends"][backend]
    x_hat, x_std = est[backend], est[f"{backend}_std"]
    for target in ("x", "x_noiseless"):
        for j in range(2):
            assert m["rmse"][target][j] == pytest.approx(rmse_loop(data[target], x_hat, j),
                                                         rel=1e-12)
            assert m["rmse_first50"][target][j] == pytest.approx(
                rmse_loop(data[target], x_hat, j, 0, 50), rel=1e-12)
            assert m["rmse_after50"][target][j] == pytest.approx(
                rmse_loop(data[target], x_hat, j, 50), rel=1e-12)
            abs_err = [abs(float(a) - float(b)) for a, b in
                       zip(data[target][..., j].ravel(), x_hat[..., j].ravel(), strict=True)]
            assert m["mae"][target][j] == pytest.approx(sum(abs_err) / len(abs_err), rel=1e-12)
    unphysical = sum(not (0 < a <= 100 and b > 0) for a, b in x_hat.reshape(-1, 2).tolist())
    assert m["n_unphysical"] == unphysical
    for j in range(2):
        inside = [abs(float(a) - float(b)) <= 1.96 * float(s) for a, b, s in
                  zip(data["x"][..., j].ravel(), x_hat[..., j].ravel(), x_std[..., j].ravel(),
                      strict=True)]
        assert m["coverage95"]["x"][j] == pytest.approx(sum(inside) / len(inside), abs=1e-15)
    ms = timings[backend].ravel()
    assert m["ms_per_step"]["mean"] == pytest.approx(ms.mean(), rel=1e-12)
    assert m["ms_per_step"]["std"] == pytest.approx(ms.std(), rel=1e-12)
    assert m["ms_per_step"]["p50"] == pytest.approx(np.median(ms), rel=1e-12)
    assert m["ms_per_step"]["p99"] == pytest.approx(np.quantile(ms, 0.99), rel=1e-12)
    assert m["ms_per_step"]["mean"] > 0 and m["n_failed"] == 0


@pytest.mark.parametrize("backend, make", [
    ("ekf_oracle", lambda p: EKF(p)),
    ("ekf_augmented", lambda p: AugmentedEKF(p)),
    ("ekf_nominal", lambda p: EKF(None)),
])
def test_estimates_are_the_filters_own_steps(tiny, backend, make):
    data, _, est, _, _ = tiny
    for i in range(data["u"].shape[0]):
        f = make(data["params"][i])
        for k in range(data["u"].shape[1]):
            e = f.step(data["u"][i, k], data["y"][i, k])
            np.testing.assert_array_equal(est[backend][i, k], e.x_hat)
            np.testing.assert_array_equal(est[f"{backend}_std"][i, k], e.x_std)


def test_metrics_json_has_the_spec_schema(tiny):
    data, metrics, est, _, out = tiny
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(metrics))
    assert on_disk["n"] == 3 and on_disk["T"] == 60 and on_disk["instances"] == [0, 3]
    assert set(on_disk["backends"]) == set(EKFS)
    for m in on_disk["backends"].values():
        for key in ("rmse", "mae", "rmse_first50", "rmse_after50"):
            assert set(m[key]) == {"x", "x_noiseless"}
            assert all(len(v) == 2 and all(isinstance(a, float) for a in v)
                       for v in m[key].values())
        assert "rmse_after500" not in m  # T = 60
        assert len(m["coverage95"]["x"]) == 2
        assert set(m["ms_per_step"]) == {"mean", "std", "p50", "p99"}
    assert set(est) == {*EKFS, *(f"{b}_std" for b in EKFS)}
    assert all(v.shape == (3, 60, 2) for v in est.values())


def test_report_and_figures_are_written(tiny):
    _, metrics, _, _, out = tiny
    text = (out / "report.md").read_text()
    for b in EKFS:
        r = metrics["backends"][b]["rmse"]["x"]
        assert f"| `{b}` | {r[0]:.3g} / {r[1]:.3g} |" in text
    assert "Machine:" in text and "torch threads 1" in text
    for name in ("abs_error_x1.png", "abs_error_x2.png", "boxplot.png", "cpu_time.png"):
        blob = (out / name).read_bytes()
        assert blob[:8] == PNG_SIGNATURE and len(blob) > 5000, name
        assert f"]({name})" in text


def test_long_streams_report_rmse_before_and_after_500(tmp_path):
    path = make_set(tmp_path / "l.npz", 2, 520, seed=5)
    metrics = ev.evaluate(path, tmp_path / "r", ["ekf_nominal"], progress=False, figures=False)
    est = np.load(tmp_path / "r" / "estimates.npz")["ekf_nominal"]
    data = load_experiments(path)
    after = metrics["backends"]["ekf_nominal"]["rmse_after500"]
    before = metrics["backends"]["ekf_nominal"]["rmse_50to500"]
    for j in range(2):
        assert after["x"][j] == pytest.approx(rmse_loop(data["x"], est, j, 500), rel=1e-12)
        assert before["x"][j] == pytest.approx(rmse_loop(data["x"], est, j, 50, 500), rel=1e-12)
        assert after["x_noiseless"][j] == pytest.approx(
            rmse_loop(data["x_noiseless"], est, j, 500), rel=1e-12)


def test_cli_subset_equals_the_full_run(tiny, tmp_path):
    data, _, est, _, out = tiny
    res = subprocess.run(
        [sys.executable, "-m", "training.evaluate", "--test-set", str(out.parent / "s.npz"),
         "--out", str(tmp_path), "--backends", "ekf_oracle", "--instances", "1:3", "--quiet",
         "--no-figures"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    sub = np.load(tmp_path / "estimates.npz")
    np.testing.assert_array_equal(sub["ekf_oracle"], est["ekf_oracle"][1:3])
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["n"] == 2 and metrics["instances"] == [1, 3]
    assert "--instances 1:3" in metrics["command"]
    assert json.loads(res.stdout)["backends"]["ekf_oracle"]["rmse_x"] == \
        metrics["backends"]["ekf_oracle"]["rmse"]["x"]


class DivergesAt:
    """The real nominal EKF, made to report divergence at step ``k_fail`` of the instance
    whose first parameter is ``a_fail`` (fault injection for the failure path)."""

    name = "ekf"

    def __init__(self, params, a_fail: float, k_fail: int):
        self.f, self.fail, self.k_fail, self.k = EKF(None), params[0] == a_fail, k_fail, 0

    def reset(self):
        self.f.reset()
        self.k = 0

    def step(self, u, y):
        if self.fail and self.k == self.k_fail:
            raise FloatingPointError("diverged")
        self.k += 1
        return self.f.step(u, y)


def test_a_diverging_instance_is_left_out_and_counted(tiny, tmp_path, monkeypatch):
    data, metrics, est, _, out = tiny
    a_fail = data["params"][1, 0]
    monkeypatch.setitem(ev.BACKENDS, "ekf_nominal",
                        lambda p, opt: DivergesAt(p, a_fail, k_fail=30))
    m = ev.evaluate(out.parent / "s.npz", tmp_path, ["ekf_nominal"], progress=False,
                    figures=False)["backends"]["ekf_nominal"]
    got = np.load(tmp_path / "estimates.npz")["ekf_nominal"]
    assert m["n_failed"] == 1 and m["failed_instances"] == [1]
    np.testing.assert_array_equal(got[1, :30], est["ekf_nominal"][1, :30])
    assert np.isnan(got[1, 30:]).all()
    kept = [0, 2]
    for j in range(2):
        assert m["rmse"]["x"][j] == pytest.approx(
            rmse_loop(data["x"][kept], est["ekf_nominal"][kept], j), rel=1e-12)


def test_bad_requests_are_refused(tiny, tmp_path):
    _, _, _, _, out = tiny
    s = out.parent / "s.npz"
    with pytest.raises(ValueError, match="unknown backend"):
        ev.evaluate(s, tmp_path, ["ekf_oracle", "kalman"], progress=False)
    with pytest.raises(ValueError, match="0 <= I0 < I1 <= N = 3"):
        ev.evaluate(s, tmp_path, ["ekf_oracle"], instances="2:9", progress=False)
    with pytest.raises(FileNotFoundError, match="meta_filter model not found"):
        ev.evaluate(s, tmp_path, ["meta_filter"], model_path=tmp_path / "none.pt")
    d = load_experiments(s)
    d["Ts"] = np.float64(0.5)
    save_experiments(tmp_path / "ts.npz", d)
    with pytest.raises(ValueError, match="class_pf is defined for Ts = 1.0 s"):
        ev.evaluate(tmp_path / "ts.npz", tmp_path, ["class_pf"], progress=False)
    assert not (tmp_path / "metrics.json").exists()


def test_cli_error_is_a_message_not_a_traceback(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "training.evaluate", "--test-set", str(tmp_path / "no.npz"),
         "--out", str(tmp_path / "r"), "--backends", "ekf_oracle"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "no.npz" in res.stderr and "Traceback" not in res.stderr


# --- the meta-filter backend: the shipped model when there is one, else an untrained export
# (the harness's plumbing does not depend on what the model learned)

@pytest.fixture(scope="module")
def meta_model(tmp_path_factory) -> Path:
    pytest.importorskip("filters.meta", reason="filters/meta.py not there yet")
    if ev.DEFAULT_MODEL.is_file():
        return ev.DEFAULT_MODEL
    export = pytest.importorskip("training.export", reason="no model and no exporter yet")
    return export.export_untrained(tmp_path_factory.mktemp("meta") / "m.pt")


def test_meta_filter_estimates_are_the_filters_own_steps(tiny, meta_model, tmp_path):
    from filters import meta

    data, _, _, _, out = tiny
    m = ev.evaluate(out.parent / "s.npz", tmp_path, ["meta_filter"], model_path=meta_model,
                    progress=False, figures=False)["backends"]["meta_filter"]
    est = np.load(tmp_path / "estimates.npz")
    engine = meta.load_meta_filter(meta_model)
    for i in range(data["u"].shape[0]):
        f = meta.MetaFilter(engine)
        for k in range(data["u"].shape[1]):
            e = f.step(data["u"][i, k], data["y"][i, k])
            np.testing.assert_array_equal(est["meta_filter"][i, k], e.x_hat)
            np.testing.assert_array_equal(est["meta_filter_std"][i, k], e.x_std)
        f.close()
    for j in range(2):
        assert m["rmse"]["x"][j] == pytest.approx(
            rmse_loop(data["x"], est["meta_filter"], j), rel=1e-12)
    assert len(m["coverage95"]["x"]) == 2


def test_meta_filter_streams_are_released(tiny, meta_model, tmp_path):
    """More instances than the engine has stream slots: each instance's stream is closed."""
    from filters import meta

    data, _, _, _, out = tiny
    engine = meta.load_meta_filter(meta_model, max_streams=2)
    six = {k: np.concatenate([v] * 2) if k in ("u", "y", "params") else v
           for k, v in data.items()}
    run = ev.run_backend("meta_filter", lambda p: meta.MetaFilter(engine), six, progress=False)
    assert engine.n_open == 0 and not run.failed and np.isfinite(run.x_hat).all()


def test_reference_parts_merge_into_the_run_over_all_their_instances(tmp_path):
    """``report_kinds``: class_pf run on instances 0..0 and 1..2 apart (``ref_<kind>`` and
    ``ref_<kind>_rest``) gives the row of one run over 0..2 (each instance is seeded alike);
    the other backends are recomputed on the same instances."""
    from training.report_kinds import kind_table

    path = make_set(tmp_path / "s.npz", 3, 60, seed=21)
    data = load_experiments(path)
    runs = tmp_path / "runs"
    kw = dict(figures=False, progress=False)
    ev.evaluate(path, runs / "eval_k", ["ekf_nominal"], **kw)
    kw["pf_particles"] = 300
    ev.evaluate(path, runs / "ref_k", ["class_pf"], instances="0:1", **kw)
    ev.evaluate(path, runs / "ref_k_rest", ["class_pf"], instances="1:3", **kw)
    ev.evaluate(path, tmp_path / "whole", ["class_pf"], instances="0:3", **kw)
    whole = json.loads((tmp_path / "whole" / "metrics.json").read_text())["backends"]
    rows = [r for r in kind_table(runs / "eval_k").splitlines() if "(instances" in r]
    assert [r.split("|")[1].strip() for r in rows] == ["`class_pf` (instances 0..2)"]
    x2, p2 = whole["class_pf"]["rmse"]["x"]
    assert rows[0].split("|")[2].strip() == f"{x2:.3g} / {p2:.3g}"
    # a run of the other class filter beside them gets its own row, from its own run
    ev.evaluate(path, runs / "ref_k_ekf", ["class_ekf_pf"], instances="0:3", **kw)
    ekf_pf = json.loads((runs / "ref_k_ekf" / "metrics.json").read_text())["backends"]
    rows = [r for r in kind_table(runs / "eval_k").splitlines() if "(instances" in r]
    assert [r.split("|")[1].strip() for r in rows] == ["`class_pf` (instances 0..2)",
                                                      "`class_ekf_pf` (instances 0..2)"]
    x2, p2 = ekf_pf["class_ekf_pf"]["rmse"]["x"]
    assert rows[1].split("|")[2].strip() == f"{x2:.3g} / {p2:.3g}"
    (runs / "ref_k_ekf" / "metrics.json").unlink()
    # with only the first part, the EKF is recomputed on instance 0 alone
    (runs / "ref_k_rest" / "metrics.json").unlink()
    rows = [r for r in kind_table(runs / "eval_k").splitlines() if "(instances 0..0)" in r]
    est = np.load(runs / "eval_k" / "estimates.npz")["ekf_nominal"][:1]
    want = np.sqrt(np.mean((data["x"][:1] - est) ** 2, axis=(0, 1)))
    assert rows[1].split("|")[2].strip() == f"{want[0]:.3g} / {want[1]:.3g}"


def test_a_quadruple_tank_set_runs_its_class_filters(tmp_path):
    """A set of another class: every backend follows it (four states), the every-parameter
    augmented EKF is scored beside the others, the EKFs are the class's own, and a model of
    the evaporator is refused for it."""
    from plants import registry
    from training.export import export_untrained
    from training.simulate import class_prior

    qt = registry.builtin("quadruple_tank")
    sets = sample_instances(3, 60, torch.Generator().manual_seed(41),
                            class_prior("quadruple_tank", inputs="steps"))
    sets.pop("n_rejected")
    path = tmp_path / "qt.npz"
    save_experiments(path, sets, "quadruple_tank")
    backends = ["ekf_oracle", "ekf_augmented", "ekf_augmented_all", "ekf_nominal"]
    m = ev.evaluate(path, tmp_path / "out", backends, progress=False)
    assert m["plant"] == "quadruple_tank" and m["plant_fingerprint"] == qt.fingerprint
    assert m["state_names"] == ["h1", "h2", "h3", "h4"]
    est = np.load(tmp_path / "out" / "estimates.npz")
    for b in backends:
        assert len(m["backends"][b]["rmse"]["x"]) == 4 and m["backends"][b]["n_unphysical"] == 0
        assert est[b].shape == (3, 60, 4)
    # ekf_oracle is the class's EKF with each instance's parameters, step by step.
    f = EKF(sets["params"][1].numpy(), plant=qt)
    ref = np.stack([f.step(sets["u"][1, k].numpy(), sets["y"][1, k].numpy()).x_hat
                    for k in range(60)])
    np.testing.assert_array_equal(est["ekf_oracle"][1], ref)
    for j in range(1, 5):
        assert (tmp_path / "out" / f"abs_error_x{j}.png").is_file()
    evap_model = export_untrained(tmp_path / "evap.pt")
    with pytest.raises(ValueError, match="a model of the class 'evaporator', not "
                                         "'quadruple_tank'"):
        ev.evaluate(path, tmp_path / "out2", ["meta_filter"], model_path=evap_model,
                    progress=False)
    with pytest.raises(ValueError, match="written for the evaporator only"):
        ev.evaluate(path, tmp_path / "out3", ["class_ekf_pf"], progress=False)
