"""Where plant classes come from: a built-in name or a plant-class file (SPEC 11.1).

``load("quadruple_tank")`` imports the built-in module ``plants.quadruple_tank``;
``load("path/to/my_plant.py")`` executes that file and takes the one
:class:`~plants.declaration.PlantClass` it defines (any variable name). Both raise
:class:`~plants.declaration.PlantClassError` with a message saying what is wrong.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
import sys
from pathlib import Path

from plants.declaration import PlantClass, PlantClassError

BUILTIN = ("evaporator", "quadruple_tank")
DEFAULT = "evaporator"


def _the_class(module, where: str) -> PlantClass:
    found = {id(v): v for v in vars(module).values() if isinstance(v, PlantClass)}
    if len(found) != 1:
        raise PlantClassError(f"{where}: a plant-class file defines exactly one PlantClass; "
                              f"found {len(found)}")
    return next(iter(found.values()))


@functools.cache
def builtin(name: str) -> PlantClass:
    """The built-in class ``name`` (one of :data:`BUILTIN`)."""
    if name not in BUILTIN:
        raise PlantClassError(f"unknown plant class {name!r}; built-in: {', '.join(BUILTIN)} "
                              "(or give a plant-class file)")
    return _the_class(importlib.import_module(f"plants.{name}"), f"plants.{name}")


def load_file(path: str | os.PathLike) -> PlantClass:
    """Execute the plant-class file at ``path`` and return its class (once per file version:
    a file changed on disk is executed again)."""
    path = Path(path)
    if not path.is_file():
        raise PlantClassError(f"plant-class file {str(path)!r} does not exist")
    stat = path.stat()
    return _load_file(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=64)
def _load_file(resolved: str, mtime_ns: int, size: int) -> PlantClass:
    path = Path(resolved)
    mod_name = f"_plant_class_{abs(hash(str(path.resolve())))}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module  # dataclasses and inspect.getsource look modules up
    try:
        spec.loader.exec_module(module)
    except PlantClassError:
        raise
    except Exception as e:
        raise PlantClassError(f"plant-class file {str(path)!r} fails to load: "
                              f"{type(e).__name__}: {e}") from e
    pc = _the_class(module, str(path))
    _SOURCES[pc.fingerprint] = resolved
    return pc


_SOURCES: dict[str, str] = {}  # fingerprint -> the file a class was loaded from


def spec_of(pc: PlantClass) -> str:
    """What :func:`load` takes to give ``pc`` again: its name if built in, else its file."""
    if pc.name in BUILTIN and builtin(pc.name) is pc:
        return pc.name
    if pc.fingerprint in _SOURCES:
        return _SOURCES[pc.fingerprint]
    raise PlantClassError(f"plant class {pc.name!r} was not loaded from a file; write it in "
                          "a plant-class file to use it by name")


def load(spec: str | os.PathLike | PlantClass | None = None) -> PlantClass:
    """A class from a built-in name, a file path, or a class (returned as it is)."""
    if isinstance(spec, PlantClass):
        return spec
    spec = DEFAULT if spec is None else os.fspath(spec)
    if spec in BUILTIN:
        return builtin(spec)
    if spec.endswith(".py") or os.sep in spec or Path(spec).is_file():
        return load_file(spec)
    raise PlantClassError(f"unknown plant class {spec!r}; built-in: {', '.join(BUILTIN)} "
                          "(or give a plant-class file)")
