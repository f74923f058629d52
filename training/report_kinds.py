"""One table per input kind, from the evaluations of ``make report`` (and ``make reference``).

    python -m training.report_kinds runs/eval_prbs runs/eval_operating ... > runs/kinds.md

Each DIR is a ``training.evaluate`` output; the table of a kind lists every backend's RMSE
(all samples, k < 200, k >= 200), 95 % coverage and unphysical estimates, and the
measurement alone as the P2 estimate (``y alone``). Where ``make reference`` wrote
``ref_<kind>`` beside ``eval_<kind>``, the class particle filter follows, with every
backend of the evaluation recomputed on the same subset of instances beside it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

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
    ref = eval_dir.parent / f"ref_{kind}"
    if (ref / "metrics.json").exists():
        rm = json.loads((ref / "metrics.json").read_text())
        r0, r1 = rm["instances"]
        lines += _rows(rm, f" (instances {r0}..{r1 - 1})")
        est = np.load(eval_dir / "estimates.npz")
        for name in metrics["backends"]:
            x_hat = est[name][r0 - i0:r1 - i0]
            rmse = np.sqrt(np.mean((data["x"][r0:r1] - x_hat) ** 2, axis=(0, 1)))
            lines.append(f"| `{name}` (instances {r0}..{r1 - 1}) | "
                         f"{_f(rmse[0])} / {_f(rmse[1])} | | | | |")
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
