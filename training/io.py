"""The experiment-set file (SPEC 4): write, read and validate.

An experiment set is an ``.npz`` archive of float64 arrays, N instances of T samples:

==============  ==========  ====================================================
key             shape       meaning
==============  ==========  ====================================================
``u``           (N, T, 2)   input ``(P100, F200)`` held over ``[k, k+1)``
``y``           (N, T, 1)   measurement ``P2 + v``
``x``           (N, T, 2)   true state ``(X2, P2)`` (with process noise)
``x_noiseless`` (N, T, 2)   same instance, ``w = 0``
``params``      (N, 19)     each instance's parameters, ``plant.PARAM_NAMES`` order
``param_names`` (19,)       the names, fixed-width unicode (never an object array)
``Ts``          ()          sampling time [s]
==============  ==========  ====================================================

Reading is deliberately strict about what the tools depend on and lenient about the rest,
so that sets made by other programs load:

- every key above is required (SPEC 4 makes them part of the format);
- numeric arrays of any real dtype (float32, int, ...) are accepted and converted to
  float64; ``y`` of shape (N, T) is accepted and read as (N, T, 1) (there is one output,
  so the reshape is unambiguous);
- ``param_names`` must equal ``plant.PARAM_NAMES`` in that order (a set in another order
  would silently give the wrong parameters to every filter);
- all values finite, parameters > 0 (every coefficient of the class is positive), Ts > 0;
- extra keys are ignored.

Files are read with ``allow_pickle=False``: an object array is refused, never unpickled.
Every problem raises ``ValueError`` naming the key, what was found and what was expected.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from plants import evaporator as plant

# key -> expected shape, with "N" and "T" standing for the set's sizes.
SHAPES: dict[str, tuple] = {
    "u": ("N", "T", plant.NU),
    "y": ("N", "T", plant.NY),
    "x": ("N", "T", plant.NX),
    "x_noiseless": ("N", "T", plant.NX),
    "params": ("N", plant.N_PARAMS),
}
KEYS = (*SHAPES, "param_names", "Ts")


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _as_float64(key: str, a) -> np.ndarray:
    """``a`` as a float64 array; ValueError for non-numeric (object, str, bool, complex)."""
    a = np.asarray(a)
    if a.dtype == object:
        raise ValueError(f"experiment set: {key!r} is an object array; expected float64 numbers")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"experiment set: {key!r} has dtype {a.dtype}; expected float64 numbers")
    return a.astype(np.float64, copy=False)


def validate(sets: Mapping) -> dict[str, np.ndarray]:
    """Check a mapping of arrays against SPEC 4; return the normalised set.

    Returns a new dict with exactly the keys of :data:`KEYS`: float64 arrays of the shapes
    in :data:`SHAPES` (``y`` reshaped to (N, T, 1) when given as (N, T)), ``param_names``
    as a (19,) unicode array and ``Ts`` as a float64 0-d array. Raises ``ValueError``.
    """
    missing = [k for k in KEYS if k not in sets]
    if missing:
        raise ValueError(
            f"experiment set: missing key(s) {', '.join(map(repr, missing))}; "
            f"expected keys {', '.join(KEYS)} (SPEC 4)")
    out: dict[str, np.ndarray] = {}
    for key in SHAPES:
        out[key] = _as_float64(key, sets[key])
    if out["y"].ndim == 2:  # (N, T): the single output without its trailing axis
        out["y"] = out["y"][..., None]
    if out["u"].ndim != 3:
        raise ValueError(f"experiment set: 'u' has shape {out['u'].shape}; expected (N, T, 2)")
    N, T = out["u"].shape[:2]
    if N < 1 or T < 1:
        raise ValueError(f"experiment set: 'u' has shape {out['u'].shape}; expected N, T >= 1")
    sizes = {"N": N, "T": T}
    for key, shape in SHAPES.items():
        want = tuple(sizes.get(s, s) for s in shape)
        if out[key].shape != want:
            raise ValueError(
                f"experiment set: {key!r} has shape {out[key].shape}; expected "
                f"{_shape_text(want)} = {_shape_text(shape)} with N={N}, T={T} taken from 'u'")
        bad = ~np.isfinite(out[key])
        if bad.any():
            i = tuple(int(j) for j in np.argwhere(bad)[0])
            raise ValueError(
                f"experiment set: {key!r} has {int(bad.sum())} non-finite value(s) "
                f"(first at index {i}: {out[key][i]}); expected finite numbers")
    if (out["params"] <= 0).any():
        n, j = (int(v) for v in np.argwhere(out["params"] <= 0)[0])
        raise ValueError(
            f"experiment set: 'params' must be > 0; instance {n} has "
            f"{plant.PARAM_NAMES[j]} = {out['params'][n, j]}")

    names = np.asarray(sets["param_names"])
    if names.dtype.kind != "U" or names.shape != (plant.N_PARAMS,):
        raise ValueError(
            f"experiment set: 'param_names' has dtype {names.dtype} and shape {names.shape}; "
            f"expected a ({plant.N_PARAMS},) unicode string array")
    if tuple(names.tolist()) != plant.PARAM_NAMES:
        raise ValueError(
            f"experiment set: 'param_names' is {names.tolist()}; expected exactly "
            f"{list(plant.PARAM_NAMES)} in that order")
    out["param_names"] = names

    Ts = _as_float64("Ts", sets["Ts"])
    if Ts.size != 1 or not np.isfinite(Ts).all() or float(Ts.reshape(())) <= 0:
        raise ValueError(f"experiment set: 'Ts' is {Ts!r}; expected one finite number > 0 [s]")
    out["Ts"] = Ts.reshape(())
    return out


def save_experiments(path: str | os.PathLike, sets: Mapping) -> dict[str, np.ndarray]:
    """Validate ``sets`` (arrays or CPU tensors) and write them to ``path`` (``.npz``).

    ``param_names`` and ``Ts`` default to ``plant.PARAM_NAMES`` and ``plant.TS`` when
    absent. Writes uncompressed (the arrays are dense noise, compression gains little).
    Returns the validated set that was written.
    """
    full = dict(sets)
    full.setdefault("param_names", np.array(plant.PARAM_NAMES))
    full.setdefault("Ts", plant.TS)
    full = {k: (v.detach().cpu().numpy() if hasattr(v, "detach") else v) for k, v in full.items()}
    out = validate(full)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # a file object, so numpy does not append ".npz"
        np.savez(f, **out)
    return out


def load_experiments(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read and validate the experiment set at ``path`` (see the module docstring).

    Returns the dict of :func:`validate`. Raises ``ValueError`` for a file that is not an
    ``.npz`` archive, holds object arrays, or breaks the format; ``FileNotFoundError`` if
    there is no such file.
    """
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        # numpy takes any file that is neither .npz nor .npy for a pickle, and refuses it
        raise ValueError(f"experiment set {os.fspath(path)!r}: not a readable .npz archive "
                         f"(numpy: {e})") from e
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"experiment set {os.fspath(path)!r}: a single .npy array, not an .npz")
    with archive:
        arrays = {}
        for key in archive.files:
            try:
                arrays[key] = archive[key]
            except ValueError as e:  # numpy refuses object arrays when allow_pickle=False
                raise ValueError(
                    f"experiment set {os.fspath(path)!r}: {key!r} is an object array "
                    f"(pickled), which is never loaded; expected numeric arrays and a "
                    f"unicode 'param_names'") from e
    try:
        return validate(arrays)
    except ValueError as e:
        raise ValueError(f"{os.fspath(path)!r}: {e}") from None
