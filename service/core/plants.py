"""The plant classes a service serves (SPEC 11.2), and the model file of each.

``EVAP_PLANTS`` names them (built-in names or plant-class files; default every built-in
class), ``EVAP_DEFAULT_PLANT`` the class of a session created without one. The meta-filter
model of a class comes from ``EVAP_MODELS`` (``<class>=<path>`` pairs, or a directory holding
``<class>.pt``); the evaporator's is ``EVAP_MODEL`` unless a pair names it. A class without a
model file serves the EKF backends only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from filters.support import default_support
from plants import registry
from plants.declaration import PlantClass, PlantClassError
from service.core.errors import UnknownPlantError
from service.settings import DEFAULT_MODEL, Settings


@dataclass(frozen=True)
class ServedPlants:
    """The classes by name, in the order EVAP_PLANTS gives them, and the default's name."""

    classes: dict[str, PlantClass]
    default: str
    models: dict[str, Path | None]  # where each class's model file is looked for

    def get(self, name: str | None) -> PlantClass:
        """The class ``name`` (None: the default); :class:`UnknownPlantError` naming those
        served otherwise."""
        pc = self.classes.get(self.default if name is None else name)
        if pc is None:
            raise UnknownPlantError(f"unknown plant class {name!r}; this service serves "
                                    f"{', '.join(self.classes)} (EVAP_PLANTS)")
        return pc

    def names(self) -> list[str]:
        return list(self.classes)


def served_plants(settings: Settings) -> ServedPlants:
    """The classes and model paths the settings name; ``ValueError`` saying which setting is
    wrong (the start stops with it)."""
    specs = [s.strip() for s in settings.plants.split(",") if s.strip()] or list(registry.BUILTIN)
    classes: dict[str, PlantClass] = {}
    for spec in specs:
        try:
            pc = registry.load(spec)
        except PlantClassError as exc:
            raise ValueError(f"EVAP_PLANTS: {exc}") from None
        if pc.name in classes and classes[pc.name].fingerprint != pc.fingerprint:
            raise ValueError(f"EVAP_PLANTS: two different classes are named {pc.name!r}")
        classes[pc.name] = pc
    if settings.default_plant not in classes:
        raise ValueError(f"EVAP_DEFAULT_PLANT={settings.default_plant!r} is not among the "
                         f"classes served ({', '.join(classes)}; EVAP_PLANTS)")
    return ServedPlants(classes, settings.default_plant, model_paths(settings, list(classes)))


def model_paths(settings: Settings, names: list[str]) -> dict[str, Path | None]:
    """Where the model file of each class is: a ``<class>=<path>`` pair of EVAP_MODELS, else
    EVAP_MODEL for the evaporator, else ``<directory>/<class>.pt`` (EVAP_MODELS a directory,
    default the shipped models directory)."""
    raw = settings.models.strip()
    pairs: dict[str, Path] = {}
    directory = DEFAULT_MODEL.parent
    if "=" in raw:
        for item in filter(None, (i.strip() for i in raw.split(","))):
            name, sep, path = item.partition("=")
            if not sep or not name.strip() or not path.strip():
                raise ValueError(f"EVAP_MODELS: {item!r} is not <class>=<path>")
            pairs[name.strip()] = Path(path.strip())
        unknown = sorted(set(pairs) - set(names))
        if unknown:
            raise ValueError(f"EVAP_MODELS names classes that are not served: "
                             f"{', '.join(unknown)} (EVAP_PLANTS: {', '.join(names)})")
    elif raw:
        directory = Path(raw)
        if not directory.is_dir():
            raise ValueError(f"EVAP_MODELS={raw!r} is neither a directory nor <class>=<path> "
                             "pairs")
    out: dict[str, Path | None] = {}
    for name in names:
        if name in pairs:
            out[name] = pairs[name]
        elif name == registry.DEFAULT:
            out[name] = settings.model
        else:
            out[name] = directory / f"{name}.pt"
    return out


def describe(pc: PlantClass) -> dict:
    """A class as ``GET /plants`` lists it (without what the service adds: backends, model)."""
    def var(v) -> dict:
        return {"name": v.name, "unit": v.unit, "low": v.low, "high": v.high}
    band = default_support(pc)  # u_s +/- u_amplitude, as the meta-filter's fallback support
    return {"name": pc.name, "description": pc.description, "fingerprint": pc.fingerprint,
            "Ts": pc.Ts, "states": [var(v) for v in pc.states],
            "inputs": [var(v) for v in pc.inputs], "outputs": [var(v) for v in pc.outputs],
            "params": {p: {"nominal": n, "spread": s} for p, n, s in
                       zip(pc.param_names, pc.nominal, pc.spread, strict=True)},
            "input_band": {"u_low": band.u_low.tolist(), "u_high": band.u_high.tolist()},
            "x_s": list(pc.x_s), "u_s": list(pc.u_s)}
