"""The experiment-set file (SPEC 4, SPEC 11.2): write, read and validate.

An experiment set is an ``.npz`` archive of float64 arrays, N instances of T samples of
one plant class (sizes nx, nu, ny, n_params; the evaporator: 2, 2, 1, 19):

======================  ===============  ============================================
key                     shape            meaning
======================  ===============  ============================================
``u``                   (N, T, nu)       input (evaporator ``(P100, F200)``), held over
                                         ``[k, k+1)``
``y``                   (N, T, ny)       measurement (evaporator ``P2 + v``)
``x``                   (N, T, nx)       true state (with process noise)
``x_noiseless``         (N, T, nx)       same instance, ``w = 0``
``params``              (N, n_params)    each instance's parameters, the class's order
``param_names``         (n_params,)      the names, fixed-width unicode (never objects)
``Ts``                  ()               sampling time [s]
``plant``               ()               the class's name (unicode); optional
``plant_fingerprint``   ()               its declaration's fingerprint; optional
======================  ===============  ============================================

A set without ``plant`` (written elsewhere) is read as the class the reader names (default
the evaporator). A set whose ``plant`` differs from the class the reader names is refused;
one whose fingerprint differs from today's declaration is read with a warning.

Reading is deliberately strict about what the tools depend on and lenient about the rest,
so that sets made by other programs load:

- every key above is required (SPEC 4 makes them part of the format);
- numeric arrays of any real dtype (float32, int, ...) are accepted and converted to
  float64; ``y`` of shape (N, T) is accepted and read as (N, T, 1) (there is one output,
  so the reshape is unambiguous);
- ``param_names`` must equal the class's ``param_names`` in that order (a set in another order
  would silently give the wrong parameters to every filter);
- all values finite, parameters > 0 where the nominal value is (coefficients), Ts > 0;
- extra keys are ignored.

Files are read with ``allow_pickle=False``: an object array is refused, never unpickled.
Every problem raises ``ValueError`` naming the key, what was found and what was expected.
"""

from __future__ import annotations

import os
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from plants import registry
from plants.declaration import PlantClass

KEYS = ("u", "y", "x", "x_noiseless", "params", "param_names", "Ts")
CLASS_KEYS = ("plant", "plant_fingerprint")


def shapes(pc: PlantClass) -> dict[str, tuple]:
    """key -> expected shape, with "N" and "T" standing for the set's sizes."""
    return {"u": ("N", "T", pc.nu), "y": ("N", "T", pc.ny), "x": ("N", "T", pc.nx),
            "x_noiseless": ("N", "T", pc.nx), "params": ("N", len(pc.params))}


SHAPES = shapes(registry.builtin("evaporator"))


def set_class(sets: Mapping, plant: str | PlantClass | None = None) -> PlantClass:
    """The class of a set: the one ``plant`` names (default: the set's own built-in class,
    else the evaporator); ``ValueError`` when the set names another class."""
    named = str(np.asarray(sets["plant"])) if "plant" in sets else None
    if plant is None:
        plant = named if named in registry.BUILTIN else registry.DEFAULT
        if named is not None and named not in registry.BUILTIN:
            raise ValueError(f"experiment set: of the class {named!r}, which is not built "
                             "in; name its plant-class file (--plant FILE)")
    pc = registry.load(plant)
    if named is not None and named != pc.name:
        raise ValueError(f"experiment set: of the class {named!r}, not {pc.name!r}")
    if "plant_fingerprint" in sets:
        fp = str(np.asarray(sets["plant_fingerprint"]))
        if fp != pc.fingerprint:
            warnings.warn(f"experiment set: written by the class {pc.name!r} with fingerprint "
                          f"{fp}; today's declaration has {pc.fingerprint}", stacklevel=3)
    return pc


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


def validate(sets: Mapping, plant: str | PlantClass | None = None) -> dict[str, np.ndarray]:
    """Check a mapping of arrays against SPEC 4 for its class (:func:`set_class`); return
    the normalised set.

    Returns a new dict with the keys of :data:`KEYS`: float64 arrays of the class's shapes
    (``y`` reshaped to (N, T, 1) when given as (N, T) for a one-output class),
    ``param_names`` as a unicode array and ``Ts`` as a float64 0-d array; and ``plant`` (the
    class's name) and ``plant_fingerprint`` (when the set has one) as 0-d unicode arrays.
    Raises ``ValueError``.
    """
    missing = [k for k in KEYS if k not in sets]
    if missing:
        raise ValueError(
            f"experiment set: missing key(s) {', '.join(map(repr, missing))}; "
            f"expected keys {', '.join(KEYS)} (SPEC 4)")
    pc = set_class(sets, plant)
    SHAPES = shapes(pc)  # noqa: N806
    out: dict[str, np.ndarray] = {}
    for key in SHAPES:
        out[key] = _as_float64(key, sets[key])
    if out["y"].ndim == 2 and pc.ny == 1:  # (N, T): the single output without its last axis
        out["y"] = out["y"][..., None]
    if out["u"].ndim != 3:
        raise ValueError(f"experiment set: 'u' has shape {out['u'].shape}; expected "
                         f"(N, T, {pc.nu})")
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
    positive = np.array(pc.nominal) > 0
    if (out["params"][:, positive] <= 0).any():
        n, j = (int(v) for v in np.argwhere((out["params"] <= 0) & positive)[0])
        raise ValueError(
            f"experiment set: 'params' must be > 0; instance {n} has "
            f"{pc.param_names[j]} = {out['params'][n, j]}")

    names = np.asarray(sets["param_names"])
    n_params = len(pc.params)
    if names.dtype.kind != "U" or names.shape != (n_params,):
        raise ValueError(
            f"experiment set: 'param_names' has dtype {names.dtype} and shape {names.shape}; "
            f"expected a ({n_params},) unicode string array")
    if tuple(names.tolist()) != pc.param_names:
        raise ValueError(
            f"experiment set: 'param_names' is {names.tolist()}; expected exactly "
            f"{list(pc.param_names)} in that order")
    out["param_names"] = names

    Ts = _as_float64("Ts", sets["Ts"])
    if Ts.size != 1 or not np.isfinite(Ts).all() or float(Ts.reshape(())) <= 0:
        raise ValueError(f"experiment set: 'Ts' is {Ts!r}; expected one finite number > 0 [s]")
    out["Ts"] = Ts.reshape(())
    out["plant"] = np.array(pc.name)
    if "plant_fingerprint" in sets:
        out["plant_fingerprint"] = np.array(str(np.asarray(sets["plant_fingerprint"])))
    return out


def save_experiments(path: str | os.PathLike, sets: Mapping,
                     plant: str | PlantClass | None = None) -> dict[str, np.ndarray]:
    """Validate ``sets`` (arrays or CPU tensors) of the class ``plant`` (default the
    evaporator) and write them to ``path`` (``.npz``).

    ``param_names``, ``Ts``, ``plant`` and ``plant_fingerprint`` default to the class's when
    absent. Writes uncompressed (the arrays are dense noise, compression gains little).
    Returns the validated set that was written.
    """
    pc = registry.load(plant)
    full = dict(sets)
    full.setdefault("param_names", np.array(pc.param_names))
    full.setdefault("Ts", pc.Ts)
    full.setdefault("plant", pc.name)
    full.setdefault("plant_fingerprint", pc.fingerprint)
    full = {k: (v.detach().cpu().numpy() if hasattr(v, "detach") else v) for k, v in full.items()}
    out = validate(full, pc)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # a file object, so numpy does not append ".npz"
        np.savez(f, **out)
    return out


def load_experiments(path: str | os.PathLike,
                     plant: str | PlantClass | None = None) -> dict[str, np.ndarray]:
    """Read and validate the experiment set at ``path`` (see the module docstring), of the
    class ``plant`` (default: the class the set names, else the evaporator).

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
        return validate(arrays, plant)
    except ValueError as e:
        raise ValueError(f"{os.fspath(path)!r}: {e}") from None
