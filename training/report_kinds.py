"""One table per input kind, from the evaluations of ``make report`` (and ``make reference``).

    python -m training.report_kinds runs/eval_prbs runs/eval_operating ... > runs/kinds.md

Each DIR is a ``training.evaluate`` output; the table of a kind lists every backend's RMSE
(all samples, k < 200, k >= 200), 95 % coverage and unphysical estimates, and the
measurement alone as the P2 estimate (``y alone``). Where ``make reference`` wrote
``ref_<kind>`` beside ``eval_<kind>`` (and any ``ref_<kind>_<part>``: more instances of the
same set, run apart; the filter is seeded per instance, so parts equal one run), each class
filter found there (``class_pf``, ``class_ekf_pf``) follows, with every backend of the
evaluation recomputed on the same instances beside it (unless it ran on all of them).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from training.evaluate import Run, backend_metrics
from training.io import load_experiments
from training.report import _f, _pair

HEAD = ["backend", "RMSE X2 / P2", "k<200", "k>=200", "95% coverage", "unphysical"]


def _rows(metrics: dict, suffix: str = "") -> list[str]:
    rows = []
    for name, m in metrics["backends"].items():
        cells = [f"`{name}`{suffix}", _pair(m["rmse"]), _pair(m.get("rmse_first200")),
                 _pair(m.get("rmse_after200")), _pair(m.get("coverage95")),
                 str(m.get("n_unphysical", "-"))]
        rows.append("| " + " | ".join(cells) + " |")
    return rows


REFERENCES = ("class_pf", "class_ekf_pf")  # the class filters of ``make reference``


def _reference(eval_dir: Path, kind: str, test_set: str, backend: str = "class_pf"):
    """A class filter's runs on ``test_set`` beside ``eval_dir``: ``ref_<kind>`` and any
    ``ref_<kind>_<part>`` (e.g. the rest of the set, run apart) that hold ``backend``,
    merged by instance. Returns (instances (sorted), x_hat, x_std) or None when there is
    none."""
    idx, x_hat, x_std, names = [], [], [], []
    for d in sorted(eval_dir.parent.glob(f"ref_{kind}*")):
        if not (d / "metrics.json").exists() or not (
                d.name == f"ref_{kind}" or d.name.startswith(f"ref_{kind}_")):
            continue
        rm = json.loads((d / "metrics.json").read_text())
        # e.g. ref_operating_seed7 beside ref_operating; or a run of the other filter
        if rm["test_set"] != test_set or backend not in rm["backends"]:
            continue
        r0, r1 = rm["instances"]
        est = np.load(d / "estimates.npz")
        idx.append(np.arange(r0, r1))
        x_hat.append(est[backend])
        x_std.append(est[f"{backend}_std"])
        names.append(d.name)
    if not idx:
        return None
    idx, x_hat, x_std = np.concatenate(idx), np.concatenate(x_hat), np.concatenate(x_std)
    if len(np.unique(idx)) != len(idx):
        raise ValueError(f"the {backend} runs of {kind} overlap: {names}")
    order = np.argsort(idx)
    return idx[order], x_hat[order], x_std[order]


def _label(idx: np.ndarray) -> str:
    runs, start = [], idx[0]
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        if b != a + 1:
            runs.append((start, a))
            start = b
    runs.append((start, idx[-1]))
    return ", ".join(f"{a}..{b}" for a, b in runs)


def kind_table(eval_dir: Path) -> str:
    metrics = json.loads((eval_dir / "metrics.json").read_text())
    data = load_experiments(metrics["test_set"])
    i0, i1 = metrics["instances"]
    y_rmse = float(np.sqrt(np.mean((data["y"][i0:i1, :, 0] - data["x"][i0:i1, :, 1]) ** 2)))
    kind = eval_dir.name.removeprefix("eval_")
    lines = [f"### {kind}: {metrics['n']} x {metrics['T']} (`{metrics['test_set']}`)", "",
             "| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
    lines += _rows(metrics)
    lines.append(f"| y alone (P2) | - / {_f(y_rmse)} | | | | |")
    for backend in REFERENCES:
        ref = _reference(eval_dir, kind, metrics["test_set"], backend)
        if ref is None:
            continue
        idx, pf_x, pf_std = ref
        if idx.min() < i0 or idx.max() >= i1:
            raise ValueError(f"{backend} of {kind} ran on instances outside {eval_dir}'s")
        # Every row on the instances the particle filter ran on, by the evaluation's own
        # metric code (the estimates are what training.evaluate wrote).
        sub = {t: data[t][idx] for t in ("u", "x", "x_noiseless")}
        est = np.load(eval_dir / "estimates.npz")
        runs = {backend: (pf_x, pf_std)}
        runs |= {name: (est[name][idx - i0], est[f"{name}_std"][idx - i0]
                        if f"{name}_std" in est else None) for name in metrics["backends"]}
        ms = np.zeros(pf_x.shape[:2])
        if len(idx) == i1 - i0:  # every instance: the rows above are the same set
            runs = {backend: runs[backend]}
        sub_metrics = {"backends": {name: backend_metrics(sub, Run(x, s, ms, []))
                                    for name, (x, s) in runs.items()}}
        lines += _rows(sub_metrics, f" (instances {_label(idx)})")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m training.report_kinds", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", type=Path, help="training.evaluate output folders")
    args = ap.parse_args(argv)
    missing = [d for d in args.dirs if not (d / "metrics.json").exists()]
    if missing:
        ap.error(f"no metrics.json in {', '.join(map(str, missing))}: run training.evaluate")
    print("\n".join(kind_table(d) for d in args.dirs))


if __name__ == "__main__":
    main()
