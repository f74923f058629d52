"""The evaluation report: ``report.md`` (results table) and the PNG figures.

Figures, after the paper's: ``abs_error_x1.png`` / ``abs_error_x2.png`` / ... one per state
of the set's class (Figs. 3 and 5:
mean +/- std over instances of ``|x - x_hat|`` at each k, one line and band per
backend), ``boxplot.png`` (Fig. 6: the absolute error over all instances and samples,
per backend and state) and ``cpu_time.png`` (Fig. 4: time per step at each k, mean +/- std
over instances). Errors are against the true state ``x`` (SPEC 1, decision 7).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from plants import registry
from plants.declaration import PlantClass

FIGURES = ("abs_error_x1.png", "abs_error_x2.png", "boxplot.png", "cpu_time.png")
COLORS = {"meta_filter": "tab:blue", "ekf_oracle": "tab:green", "ekf_augmented": "tab:orange",
          "ekf_nominal": "tab:red", "class_pf": "tab:purple",
          "meta_filter_full_window": "tab:cyan", "ekf_augmented_all": "tab:brown"}
# ekf_augmented sits on top of ekf_oracle (and the full window near meta_filter): keep both visible
LINESTYLES = {"ekf_augmented": "--", "meta_filter_full_window": ":"}


def state_labels(pc: PlantClass) -> tuple[str, ...]:
    """``x1 = X2 [%]``, ... for the class's states."""
    return tuple(f"x{i + 1} = {v.name} [{v.unit}]" for i, v in enumerate(pc.states))


def _class(data: dict) -> PlantClass:
    name = str(data.get("plant", registry.DEFAULT))
    return registry.load(name if name in registry.BUILTIN else registry.DEFAULT)


def figure_names(nx: int) -> tuple[str, ...]:
    return (*(f"abs_error_x{j + 1}.png" for j in range(nx)), "boxplot.png", "cpu_time.png")


STATE_LABELS = state_labels(registry.builtin("evaporator"))


def _ok(runs: dict, name: str, n: int) -> np.ndarray:
    return np.setdiff1d(np.arange(n), runs[name].failed)


def _bands(ax, t, series: dict[str, np.ndarray]) -> None:
    """Mean +/- std over axis 0 of each v (n, T) as a line and a shaded band, log y axis.

    The backends differ by orders of magnitude (errors and times), so the y axis is
    logarithmic; where std exceeds the mean the band is cut at the axis' lower edge.
    """
    stats = {b: (v.mean(axis=0), v.std(axis=0)) for b, v in series.items()}
    lows = [m[m > 0].min() for m, _ in stats.values() if (m > 0).any()]
    floor = 0.5 * min(lows) if lows else 1e-6
    for name, (mean, std) in stats.items():
        color = COLORS.get(name)
        ax.plot(t, np.maximum(mean, floor), color=color, lw=1.2,
                ls=LINESTYLES.get(name, "-"), label=name)
        ax.fill_between(t, np.maximum(mean - std, floor), mean + std, color=color,
                        alpha=0.15, lw=0)
    ax.set_yscale("log")
    ax.set_ylim(bottom=floor)
    ax.set_xlim(t[0], t[-1])
    ax.grid(alpha=0.3, which="both")


def figures(out: Path, data: dict, runs: dict) -> None:
    """Write the four PNG figures into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, T = data["u"].shape[:2]
    t = np.arange(T) * float(data["Ts"])
    nx = data["x"].shape[-1]
    labels = state_labels(_class(data)) if len(state_labels(_class(data))) == nx else tuple(
        f"x{j + 1} []" for j in range(nx))
    for j in range(nx):
        fig, ax = plt.subplots(figsize=(8, 4.2))
        _bands(ax, t, {b: np.abs(data["x"][_ok(runs, b, n), :, j]
                                 - r.x_hat[_ok(runs, b, n), :, j]) for b, r in runs.items()})
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"|x{j + 1} - x̂{j + 1}|  {labels[j].split(' ')[-1]}")
        ax.set_title(f"Absolute error on {labels[j]}: mean ± std over {n} instances")
        ax.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"abs_error_x{j + 1}.png", dpi=110)
        plt.close(fig)

    fig, axes = plt.subplots(1, nx, figsize=(4 + 1.3 * len(runs) * max(1, nx // 2), 4.2))
    names = list(runs)
    for j, ax in enumerate(axes):
        errs = [np.abs(data["x"][_ok(runs, b, n), :, j]
                       - runs[b].x_hat[_ok(runs, b, n), :, j]).ravel() for b in names]
        box = ax.boxplot(errs, showfliers=False, patch_artist=True, widths=0.6,
                         medianprops={"color": "black"})
        ax.set_xticks(range(1, len(names) + 1), names, rotation=25, ha="right", fontsize=8)
        for patch, b in zip(box["boxes"], names, strict=True):
            patch.set_facecolor(COLORS.get(b, "lightgray"))
            patch.set_alpha(0.5)
        ax.set_title(f"|error| on {labels[j]}", fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"Absolute error over {n} instances x {T} samples "
                 "(box: quartiles, whiskers: 1.5 IQR, outliers not drawn)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "boxplot.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.2))
    _bands(ax, t, {b: r.ms[_ok(runs, b, n)] for b, r in runs.items()})
    ax.set_xlabel("time [s]")
    ax.set_ylabel("time per step [ms]")
    ax.set_title(f"Time per estimate: mean ± std over {n} instances")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "cpu_time.png", dpi=110)
    plt.close(fig)


def _f(v, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def _pair(d: dict | None, key: str = "x") -> str:
    return "-" if d is None else " / ".join(_f(v) for v in d[key])


def table(metrics: dict) -> str:
    """The results table (markdown) of ``metrics`` (see :func:`training.evaluate.evaluate`)."""
    after500 = metrics["T"] > 500
    nx = len(metrics.get("state_names", ("X2", "P2")))
    xs = " / ".join(f"x{j + 1}" for j in range(nx))
    head = ["backend", f"RMSE {xs}", f"RMSE noiseless {xs}", f"MAE {xs}",
            f"RMSE k<50 {xs}", f"RMSE k>=50 {xs}", f"RMSE k<200 {xs}",
            f"RMSE k>=200 {xs}"]
    head += [f"RMSE 50<=k<500 {xs}", f"RMSE k>=500 {xs}"] if after500 else []
    head += [f"95% coverage {xs}", "unphysical", "ms/step mean (p50, p99)", "failed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in metrics["backends"].items():
        t = m["ms_per_step"]
        row = [f"`{name}`", _pair(m["rmse"]), _pair(m["rmse"], "x_noiseless"), _pair(m["mae"]),
               _pair(m["rmse_first50"]), _pair(m["rmse_after50"]),
               _pair(m.get("rmse_first200")), _pair(m.get("rmse_after200"))]
        row += [_pair(m.get("rmse_50to500")), _pair(m.get("rmse_after500"))] if after500 else []
        row += [_pair(m.get("coverage95")), str(m.get("n_unphysical", "-")),
                f"{_f(t['mean'])} ({_f(t['p50'])}, {_f(t['p99'])})", str(m["n_failed"])]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write(out: Path, metrics: dict, data: dict, runs: dict, with_figures: bool = True) -> None:
    """Write ``report.md`` (and the figures unless ``with_figures`` is False) into ``out``."""
    if with_figures:
        figures(out, data, runs)
    mc = metrics["machine"]
    labels = ", ".join(state_labels(_class(data))) if data["x"].shape[-1] == len(
        state_labels(_class(data))) else "x1, x2, ... the states"
    i0, i1 = metrics["instances"]
    text = [
        "# Evaluation report", "",
        f"Test set `{metrics['test_set']}`: instances {i0}..{i1 - 1} ({metrics['n']}), "
        f"T = {metrics['T']} samples, Ts = {metrics['Ts']} s."
        + (f" Model `{metrics['model']}`." if metrics["model"] else ""), "",
        f"Class `{metrics.get('plant', 'evaporator')}`. RMSE and MAE over all instances and "
        f"samples; {labels}; against "
        "the true state x unless marked noiseless. Coverage: fraction of true states inside "
        "x_hat +/- 1.96 std. Time: " + metrics["clock"] + " of the `step` call alone.", "",
        table(metrics),
        "Command:", "", f"    {metrics['command'] or '(library call)'}", "",
        f"Machine: {mc['platform']}, {mc['processor'] or 'cpu'}, {mc['cpu_count']} CPUs, "
        f"torch threads {mc['torch_threads']}, Python {mc['python']}, torch {mc['torch']}, "
        f"numpy {mc['numpy']}; {metrics['created']}.", "",
    ]
    if with_figures:
        text += ["## Figures", ""] + [f"![{f[:-4]}]({f})"
                                      for f in figure_names(data["x"].shape[-1])] + [""]
    (out / "report.md").write_text("\n".join(text))
