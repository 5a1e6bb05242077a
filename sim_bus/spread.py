"""A fleet of trucks as data: how a campaign draws the emulated actuator of each run.

A spread file (YAML) has ``classes`` of trucks, each with a ``weight`` (drawn in proportion)
and ``draw``: a mapping from dotted parameter keys (``actuator.coulomb_friction_n``,
``effects.friction.model``, ``load.theta``, ...) to what that key gets, in file order, on top
of the parameter file. A top-level ``common`` mapping of the same form is drawn for every run
after the class. What a key can get:

* a plain value (number, string, list): exactly that;
* ``{uniform: [low, high]}``: uniform in [low, high];
* ``{choice: [a, b, ...]}``: one of them, equally likely;
* ``{scale: [low, high]}``: the value so far (from the parameter file, or ``of: VALUE``)
  times one factor uniform in [low, high]; for a list every element, for a load table
  ([[position_mm, force_n], ...]) every force;
* ``{times: KEY, uniform: [low, high]}``: the value of KEY (drawn before, or from the
  parameter file) times a factor uniform in [low, high];
* any of these with ``probability: p``: applied with probability p, else the key keeps its
  value so far.

Every draw is checked by loading the parameters with it, so a wrong key or an impossible
value is reported with the spread file and the key. The shipped default is
``sim_bus/data/fleet.yaml``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from ecu.params import PLANT_SECTIONS, ParameterError, ParameterSet, load_parameters, read_yaml

DEFAULT_SPREAD_FILE = Path(str(files("sim_bus") / "data" / "fleet.yaml"))
_FORMS = ("uniform", "choice", "scale", "times")
_KEYS = {*_FORMS, "of", "probability"}


@dataclass(frozen=True)
class TruckClass:
    name: str
    weight: float
    draw: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class Spread:
    """A validated spread file."""

    source: str
    description: str
    classes: tuple[TruckClass, ...]
    common: tuple[tuple[str, Any], ...]

    def draw(self, rng: np.random.Generator, nominal: ParameterSet) -> tuple[str, dict[str, Any]]:
        """One truck: (class name, {dotted key: value}) drawn with ``rng``."""
        weights = np.array([c.weight for c in self.classes])
        cls = self.classes[int(rng.choice(len(self.classes), p=weights / weights.sum()))]
        drawn: dict[str, Any] = {}
        for key, spec in (*cls.draw, *self.common):
            value = _draw_value(spec, key, drawn, nominal, rng)
            if value is not _KEEP:
                drawn[key] = value
        return cls.name, drawn


_KEEP = object()


def _current(key: str, drawn: dict[str, Any], nominal: ParameterSet) -> Any:
    """The value of ``key`` so far: drawn before, or the parameter file's (KeyError: no
    such parameter)."""
    if key in drawn:
        return drawn[key]
    node: Any = nominal
    for part in key.split("."):
        if not hasattr(node, part):
            raise KeyError(key)
        node = getattr(node, part)
    if dataclasses.is_dataclass(node):
        raise KeyError(key)
    return list(node) if isinstance(node, tuple) else node


def _round(x: float) -> float:
    """4 significant digits: far finer than any spread, and a report that reads."""
    return float(f"{x:.4g}")


def _scaled(value: Any, factor: float) -> Any:
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(p, (list, tuple)) and len(p) == 2 for p in value):
            return [[float(p[0]), _round(float(p[1]) * factor)] for p in value]  # a load table
        return [_round(float(v) * factor) for v in value]
    return _round(float(value) * factor)


def _draw_value(spec: Any, key: str, drawn: dict[str, Any], nominal: ParameterSet,
                rng: np.random.Generator) -> Any:
    if not isinstance(spec, dict):
        return spec
    if "probability" in spec and rng.random() >= spec["probability"]:
        return _KEEP
    if "uniform" in spec and "times" not in spec:
        lo, hi = spec["uniform"]
        return _round(float(rng.uniform(lo, hi)))
    if "choice" in spec:
        options = spec["choice"]
        return options[int(rng.integers(len(options)))]
    if "scale" in spec:
        lo, hi = spec["scale"]
        base = spec["of"] if "of" in spec else _current(key, drawn, nominal)
        if isinstance(base, (list, tuple)) and not base:
            raise ValueError(f"{key}: scale of an empty value (give the base with of:)")
        return _scaled(base, float(rng.uniform(lo, hi)))
    lo, hi = spec["uniform"]
    return _scaled(_current(spec["times"], drawn, nominal), float(rng.uniform(lo, hi)))


def _check_spec(spec: Any, where: str, source: str) -> None:
    if not isinstance(spec, dict):
        return
    unknown = set(spec) - _KEYS
    forms = [f for f in _FORMS if f in spec]
    if unknown:
        raise ParameterError(source, where, f"unknown keys {sorted(unknown)} (known: "
                             f"{sorted(_KEYS)})")
    if not forms:
        raise ParameterError(source, where, f"needs one of {list(_FORMS)}")
    if forms not in (["uniform"], ["choice"], ["scale"], ["uniform", "times"]):
        raise ParameterError(source, where, f"has {forms}: one of uniform, choice, scale, or "
                             "times with uniform")
    for name in ("uniform", "scale"):
        if name in spec:
            pair = spec[name]
            if (not isinstance(pair, list) or len(pair) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               for v in pair) or pair[0] > pair[1]):
                raise ParameterError(source, f"{where}.{name}", "must be [low, high] numbers, "
                                     "low <= high")
    if "of" in spec and "scale" not in spec:
        raise ParameterError(source, f"{where}.of", "goes with scale only")
    if "choice" in spec and (not isinstance(spec["choice"], list) or not spec["choice"]):
        raise ParameterError(source, f"{where}.choice", "must be a non-empty list")
    p = spec.get("probability", 1.0)
    if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
        raise ParameterError(source, f"{where}.probability", "must be a number in [0, 1]")


def _mapping_items(data: Any, where: str, source: str) -> tuple[tuple[str, Any], ...]:
    if not isinstance(data, dict):
        raise ParameterError(source, where, "expected a mapping of dotted parameter keys")
    for key, spec in data.items():
        section = str(key).split(".")[0]
        if section not in PLANT_SECTIONS:  # the ECU's own settings are not the truck's
            raise ParameterError(source, f"{where}.{key}", (
                f"a spread draws the truck, which has no {section} settings (it reads "
                f"{', '.join(PLANT_SECTIONS)})"))
        _check_spec(spec, f"{where}.{key}", source)
    return tuple(data.items())


def load_spread(path: Path | str | None = None, params_file: Path | str | None = None) -> Spread:
    """Read and validate a spread file (the shipped fleet when ``path`` is None): its shape,
    then every key of every class by drawing from it and loading the parameters."""
    path = Path(path) if path is not None else DEFAULT_SPREAD_FILE
    source = str(path)
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ParameterError(source, "<top level>", "expected a mapping")
    unknown = set(data) - {"description", "classes", "common"}
    if unknown:
        raise ParameterError(source, sorted(unknown)[0], "unknown key (known keys here: "
                             "classes, common, description)")
    raw_classes = data.get("classes")
    if not isinstance(raw_classes, dict) or not raw_classes:
        raise ParameterError(source, "classes", "needs at least one class of trucks")
    classes = []
    for name, body in raw_classes.items():
        where = f"classes.{name}"
        if not isinstance(body, dict):
            raise ParameterError(source, where, "must be a mapping with weight, draw "
                                 "(and description)")
        strange = sorted(set(body) - {"weight", "draw", "description"}, key=str)
        if strange:
            raise ParameterError(source, f"{where}.{strange[0]}", "unknown key (known keys "
                                 "here: description, draw, weight)")
        weight = body.get("weight", 1.0)
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or weight <= 0:
            raise ParameterError(source, f"{where}.weight", "must be a positive number")
        classes.append(TruckClass(str(name), float(weight),
                                  _mapping_items(body.get("draw", {}), f"{where}.draw", source)))
    spread = Spread(source, str(data.get("description", "")), tuple(classes),
                    _mapping_items(data.get("common", {}), "common", source))
    nominal = load_parameters(params_file)
    for cls in spread.classes:
        _check_every_value(spread, cls, nominal, params_file)
    return spread


class _Pinned(np.random.Generator):
    """A stand-in random stream that gives every draw at one end of its range and picks a
    given option of a choice: the validation walks every value a spread can give."""

    def __init__(self, end: float, option: int) -> None:
        super().__init__(np.random.PCG64(0))
        self.end, self.option = end, option

    def random(self, *args: Any, **kwargs: Any) -> Any:
        return 0.0  # every ``probability`` applies

    def uniform(self, low: Any = 0.0, high: Any = 1.0, size: Any = None) -> Any:
        return low + self.end * (high - low)

    def integers(self, low: Any, high: Any = None, *args: Any, **kwargs: Any) -> Any:
        return min(self.option, int(low if high is None else high) - 1)

    def choice(self, a: Any, *args: Any, **kwargs: Any) -> Any:
        return 0


def _check_every_value(spread: Spread, cls: TruckClass, nominal: ParameterSet,
                       params_file: Path | str | None) -> None:
    """Load the parameters with every key of the class (and of ``common``) at both ends of
    its range and with every option of every choice; an error names the file and where.
    Every key at its low end together, then at its high end: two ranged keys at opposite
    ends (a static friction drawn low against a Coulomb friction drawn high) are not tried
    (for a fleet's 20 keys, every such pair took 11 s); a run that draws an impossible
    truck so is reported with its error, naming the key, and counts as a run with an
    error."""
    items = [(f"classes.{cls.name}.draw", k, v) for k, v in cls.draw] + \
        [("common", k, v) for k, v in spread.common]
    options = max([len(v["choice"]) for _, _, v in items if isinstance(v, dict) and "choice" in v],
                  default=1)
    for end in (0.0, 1.0):
        for option in range(options):
            rng = _Pinned(end, option)
            drawn: dict[str, Any] = {}
            for where, key, spec in items:
                try:
                    value = _draw_value(spec, key, drawn, nominal, rng)
                except (KeyError, ValueError) as exc:
                    raise ParameterError(spread.source, f"{where}.{key}",
                                         f"cannot be drawn: {exc}") from None
                if value is not _KEEP:
                    drawn[key] = value
            try:
                load_parameters(params_file, drawn, spread.source)
            except ParameterError as exc:
                section = next((w for w, k, _ in items if exc.key == k
                                or exc.key.startswith((k + ".", k + "["))),
                               f"classes.{cls.name}")
                raise ParameterError(spread.source, f"{section}.{exc.key}",
                                     exc.problem) from None


def design_model_overrides(drawn: dict[str, Any]) -> dict[str, Any]:
    """What of a drawn truck the ECU's design model can be told (``--calibrated``): the
    parameters, not the structural effects it does not model."""
    return {k: v for k, v in drawn.items() if not k.startswith("effects.")}
