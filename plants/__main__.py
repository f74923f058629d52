"""``python -m plants check FILE|NAME``: is a plant class usable? (SPEC 11.1)

Loads the class (a built-in name or a plant-class file) and says, one line each:

1. the declaration loads (else the message names the field) and its fingerprint;
2. ``(x_s, u_s)`` is an equilibrium of the nominal plant: ``Ts |f(x_s, u_s)|`` at most
   ``1e-4 max(1, |x_s|)`` per state;
3. ``f`` and ``h`` agree across the numpy, torch and CasADi namespaces at random points of
   the prior (relative difference at most 1e-9);
4. the rejection rate of SPEC 1.6 on a small draw (PRBS inputs, the class's T); more than
   half rejected is a failure: the prior mostly leaves the physical range;
5. one run of the oracle EKF on an instance of that draw: finite, its RMSE per state.

Exit status 0 when every check passes, 1 otherwise. Only this command reaches out of the
package (to :mod:`training.simulate` and :mod:`filters.ekf`, the class's consumers).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from plants import mathns, registry
from plants.declaration import PlantClass, PlantClassError

AGREE_RTOL = 1e-9
EQUILIBRIUM_TOL = 1e-4
MAX_REJECTED = 0.5


def random_points(pc: PlantClass, n: int, seed: int) -> tuple[np.ndarray, ...]:
    """(x (n, nx), u (n, nu), p (n, n_params)) drawn from the prior: parameters and states
    as instances draw them, inputs uniform in the band."""
    rng = np.random.default_rng(seed)
    p = np.array(pc.nominal) * (1 + np.array(pc.spread) * rng.uniform(-1, 1, (n, len(pc.params))))
    x = np.array(pc.x_s) * (1 + np.array(pc.x0_spread) * rng.uniform(-1, 1, (n, pc.nx)))
    u = np.array(pc.u_s) + np.array(pc.u_amplitude) * rng.uniform(-1, 1, (n, pc.nu))
    return x, u, p


def namespace_disagreement(pc: PlantClass, n: int = 64, seed: int = 0) -> float:
    """Largest relative difference of f and h between numpy, torch and CasADi."""
    import casadi as ca
    import torch

    x, u, p = random_points(pc, n, seed)
    cols = lambda a: [a[:, i] for i in range(a.shape[1])]  # noqa: E731
    worst = 0.0
    for fn in (pc.rhs, pc.output):
        ref = np.stack(np.broadcast_arrays(*fn(cols(x), cols(u), cols(p), mathns.NUMPY)), -1)
        t = lambda a: [torch.from_numpy(c.copy()) for c in cols(a)]  # noqa: E731
        got_t = np.stack([np.broadcast_to(np.asarray(v), (n,)) for v in
                          fn(t(x), t(u), t(p), mathns.TORCH)], -1)
        xs, us, ps = ca.SX.sym("x", pc.nx), ca.SX.sym("u", pc.nu), ca.SX.sym("p", len(pc.params))
        out = fn([xs[i] for i in range(pc.nx)], [us[i] for i in range(pc.nu)],
                 [ps[i] for i in range(len(pc.params))], mathns.CASADI)
        F = ca.Function("F", [xs, us, ps], [ca.vertcat(*out)])
        got_c = np.array(F(x.T, u.T, p.T)).T
        scale = np.maximum(np.abs(ref), 1e-12)
        for got in (got_t, got_c):
            worst = max(worst, float(np.max(np.abs(got - ref) / scale)))
    return worst


def check(spec: str, n: int = 40, seed: int = 0) -> tuple[bool, list[str]]:
    """(usable, lines of the report) for the class ``spec`` (name or file)."""
    try:
        pc = registry.load(spec)
    except PlantClassError as e:
        return False, [f"not usable: {e}"]
    lines = [f"{pc.name} (fingerprint {pc.fingerprint}): {pc.description}",
             f"  states {', '.join(pc.state_names)}; inputs {', '.join(pc.input_names)}; "
             f"outputs {', '.join(pc.output_names)}; {len(pc.params)} parameters "
             f"({sum(s > 0 for s in pc.spread)} uncertain); Ts {pc.Ts:g} s, T {pc.T}"]
    ok = True

    res = pc.equilibrium_residual()
    tol = EQUILIBRIUM_TOL * np.maximum(1.0, np.abs(pc.x_s))
    bad = [f"{name} {r:.3g}" for name, r, t in zip(pc.state_names, res * pc.Ts, tol,
                                                    strict=True) if not r <= t]
    ok &= not bad
    lines.append(("ok    " if not bad else "FAIL  ") + "equilibrium: Ts*|f(x_s, u_s)| = "
                 + ", ".join(f"{v:.2g}" for v in res * pc.Ts)
                 + ("" if not bad else f"; x_s, u_s is not an equilibrium ({'; '.join(bad)})"))

    try:
        worst = namespace_disagreement(pc, seed=seed)
        agree = worst <= AGREE_RTOL
        msg = f"f and h agree across numpy, torch, CasADi: max rel. difference {worst:.1e}"
    except Exception as e:
        agree, msg = False, f"f and h fail in a namespace: {type(e).__name__}: {e}"
    ok &= agree
    lines.append(("ok    " if agree else "FAIL  ") + msg)

    import torch

    from training.simulate import class_prior, sample_instances

    try:
        d = sample_instances(n, pc.T, torch.Generator().manual_seed(seed),
                             class_prior(pc, inputs="prbs"))
        rate = d["n_rejected"] / (n + d["n_rejected"])
        fine = rate <= MAX_REJECTED
        msg = f"rejection rate (physical range, PRBS, {n} instances of {pc.T}): {rate:.1%}"
    except Exception as e:
        d, fine, msg = None, False, f"simulation fails: {type(e).__name__}: {e}"
    ok &= fine
    lines.append(("ok    " if fine else "FAIL  ") + msg)

    if d is not None:
        from filters.ekf import EKF

        try:
            f = EKF(d["params"][0].numpy(), plant=pc)
            u, y, x = d["u"][0].numpy(), d["y"][0].numpy(), d["x"][0].numpy()
            x_hat = np.stack([f.step(u[k], y[k]).x_hat for k in range(len(u))])
            rmse = np.sqrt(np.mean((x_hat - x) ** 2, axis=0))
            good = bool(np.isfinite(rmse).all())
            msg = "oracle EKF on one instance: RMSE " + ", ".join(
                f"{name} {r:.3g}" for name, r in zip(pc.state_names, rmse, strict=True))
        except Exception as e:
            good, msg = False, f"EKF fails: {type(e).__name__}: {e}"
        ok &= good
        lines.append(("ok    " if good else "FAIL  ") + msg)
    lines.append("usable" if ok else "not usable")
    return ok, lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m plants", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="is a plant class usable?")
    c.add_argument("plant", help="a built-in name (" + ", ".join(registry.BUILTIN)
                   + ") or a plant-class file")
    c.add_argument("--n", type=int, default=40, help="instances of the rejection draw")
    c.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    ok, lines = check(args.plant, args.n, args.seed)
    print("\n".join(lines))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
