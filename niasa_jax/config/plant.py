r"""The identified plant: what ``niasa identify`` wrote, as a simulated stage (``--plant``, ``niasa validate``).

One reader for every consumer.  :func:`read_plants` turns an identify output (``nominal.json``) into
:class:`Plant` objects — friction model name and parameters (the keys of the ``[friction]`` section
of :data:`niasa_jax.config.schema.DEFAULTS`), mass, viscous coefficient and force offset, each with its
95 % interval:

* when the document's ``nominal`` block has ``"friction": {"model", "params", "ci95"}`` and
  ``"stage": {"mass_kg", "viscous_Ns_per_m", "ci95"}`` (``identify --models``), those are used;
* otherwise the plant is the Dahl (i = 1) model of the fitted entry's ``parameters``
  (``sigma``, ``f_c``, ``mass``, ``viscous``, ``force_offset`` with their ``ci95``).

A document of several logs (``"logs": [...]``) gives one plant per log, and its ``pooled`` entry
(``identify --pooled``) the pooled plant.

**Spread.**  :meth:`Plant.overrides` with ``spread="ci"`` turns each interval into a per-trial
``normal`` distribution with std = half-width / 1.96 and the point value as mean, clipped to ±4 std
(and to the physical range): the identifier's intervals are Wald-type (estimate ± quantile × standard
error of an asymptotically normal estimator, symmetric about the estimate), so this normal puts 95 %
of the trials inside the interval, as the interval says.  ``spread="none"`` gives the point values.
Only the quantities the study may draw per trial (``config.RANDOM_KEYS``: mass, viscous, σ, F_C,
shape) get a spread; the others (Maxwell-slip element count, LuGre's σ1, Stribeck numbers) stay at
their point values.  A negative viscous estimate is clipped to 0 (the study's stage cannot gain
energy from viscous friction); the force offset is not part of a Monte Carlo trial (it is a constant
force, taken up by the integral action before a move starts) but :mod:`niasa_jax.validate` uses it.

**Fleets.**  :func:`fleet_overrides` makes one study distribution out of several per-log plants:
per parameter a normal with the mean of the per-log values and the variance of the mixture "pick a
log, then draw from its interval" (between-log variance + mean within-log variance, the law of total
variance).  The study draws parameters independently, so the correlation between parameters across
logs is not kept (stated in the JSON).

This module does not import JAX.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from . import schema as _config
from ..errors import NiasaError

Z95 = 1.959963984540054  # two-sided 95 % quantile of the standard normal
CLIP_STD = 4.0  # a drawn value stays within ±4 std of its mean
SPREADS = ("ci", "none")
FRICTION_KEYS = tuple(k for k in _config.DEFAULTS["friction"] if k not in ("model", "initial_force_fraction"))
# identify's parameter names -> (section, key)
_DAHL_FROM_FIT = {"sigma": ("friction", "sigma_N_per_m"), "f_c": ("friction", "f_c_N"), "mass": ("stage", "mass_kg"),
                  "viscous": ("stage", "viscous_Ns_per_m")}
_POSITIVE = {"sigma_N_per_m", "f_c_N", "shape", "mass_kg", "lugre_stribeck_velocity_m_s"}


@dataclasses.dataclass(frozen=True)
class Plant:
    """One identified stage (SI units): the simulated truth of ``--plant`` and of ``niasa validate``.

    Attributes:
        source: where it came from (``file`` or ``file[log i]`` / ``file[pooled]``).
        model: the friction model (a name of :data:`niasa_jax.models.friction.MODELS`).
        friction: ``{key: value}`` with the keys of the ``[friction]`` config section.
        mass_kg, viscous_Ns_per_m, offset_N: stage mass, viscous coefficient, constant force offset.
        ci95: ``{key: (lo, hi)}`` for the quantities that have an interval (friction and stage keys,
            ``offset_N``).
        usable, reason: the identifier's verdict on the fit (``nominal.usable`` / ``reason``).
    """

    source: str
    model: str
    friction: Mapping[str, float]
    mass_kg: float
    viscous_Ns_per_m: float
    offset_N: float = 0.0
    ci95: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    usable: bool = True
    reason: str = ""

    def values(self) -> dict[str, float]:
        """Every point value by its config key (friction keys, ``mass_kg``, ``viscous_Ns_per_m``, ``offset_N``)."""
        return {**self.friction, "mass_kg": self.mass_kg, "viscous_Ns_per_m": self.viscous_Ns_per_m, "offset_N": self.offset_N}

    def overrides(self, spread: str = "ci") -> dict[str, dict[str, Any]]:
        """The ``stage`` and ``friction`` study sections this plant sets (``spread``: ``ci`` or ``none``)."""
        return fleet_overrides([self], spread)

    def to_dict(self) -> dict[str, Any]:
        """The plant as plain JSON (what ``montecarlo --plant`` records)."""
        return {"source": self.source, "model": self.model, "values": self.values(),
                "ci95": {k: list(v) for k, v in self.ci95.items()}, "usable": self.usable, "reason": self.reason}


def _number(where: str, v: Any, *, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise NiasaError(f"{where} must be a {'positive' if positive else 'finite'} number, got {v!r}")
    return float(v)


def _interval(where: str, v: Any) -> tuple[float, float] | None:
    if v is None:
        return None
    if not (isinstance(v, (list, tuple)) and len(v) == 2):
        raise NiasaError(f"{where} must be an interval [lo, hi], got {v!r}")
    lo, hi = _number(f"{where}[0]", v[0]), _number(f"{where}[1]", v[1])
    if lo > hi:
        raise NiasaError(f"{where} must have lo <= hi, got [{lo:g}, {hi:g}]")
    return lo, hi


def _from_models_block(where: str, nom: Mapping[str, Any]) -> dict[str, Any]:
    """Plant fields from ``nominal.friction`` / ``nominal.stage`` (``identify --models``)."""
    fr, st = nom["friction"], nom.get("stage")
    if not isinstance(fr, Mapping):
        raise NiasaError(f"{where}: field 'nominal.friction' must be an object {{model, params, ci95}}, got {fr!r}")
    model = fr.get("model")
    if model not in _config.FRICTION_MODELS:
        raise NiasaError(f"{where}: field 'nominal.friction.model' must be one of {', '.join(_config.FRICTION_MODELS)}, got {model!r}")
    params = fr.get("params")
    if not isinstance(params, Mapping):
        raise NiasaError(f"{where}: field 'nominal.friction.params' must be an object of [friction] keys, got {params!r}")
    friction: dict[str, float] = {}
    for k, v in params.items():
        if k not in FRICTION_KEYS:
            raise NiasaError(f"{where}: field 'nominal.friction.params.{k}' is not a [friction] key; expected one of {', '.join(FRICTION_KEYS)}")
        if k == "elements":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v < 1:
                raise NiasaError(f"{where}: field 'nominal.friction.params.elements' must be an integer >= 1, got {v!r}")
            friction[k] = int(v)
            continue
        friction[k] = _number(f"{where}: field 'nominal.friction.params.{k}'", v, positive=k in _POSITIVE)
    for k in ("sigma_N_per_m", "f_c_N"):
        if model != "none" and k not in friction:
            raise NiasaError(f"{where}: field 'nominal.friction.params.{k}' is missing")
    ci = {k: _interval(f"{where}: field 'nominal.friction.ci95.{k}'", v) for k, v in (fr.get("ci95") or {}).items()}
    if not isinstance(st, Mapping):
        raise NiasaError(f"{where}: field 'nominal.stage' must be an object {{mass_kg, viscous_Ns_per_m, ci95}} "
                         f"when 'nominal.friction' is given, got {st!r}")
    out = {"model": model, "friction": friction,
           "mass_kg": _number(f"{where}: field 'nominal.stage.mass_kg'", st.get("mass_kg"), positive=True),
           "viscous_Ns_per_m": _number(f"{where}: field 'nominal.stage.viscous_Ns_per_m'", st.get("viscous_Ns_per_m", 0.0)),
           "offset_N": _number(f"{where}: field 'nominal.stage.offset_N'", st.get("offset_N", 0.0))}
    ci.update({k: _interval(f"{where}: field 'nominal.stage.ci95.{k}'", v) for k, v in (st.get("ci95") or {}).items()})
    out["ci95"] = {k: v for k, v in ci.items() if v is not None}
    return out


def _from_fit_entry(where: str, entry: Mapping[str, Any]) -> dict[str, Any]:
    """A Dahl plant from a fitted entry's ``parameters`` (what ``niasa identify`` writes without --models)."""
    ps = entry.get("parameters")
    if not isinstance(ps, Mapping):
        raise NiasaError(f"{where} has no 'parameters' block; expected the output of `niasa identify LOG --out FILE`")
    vals: dict[str, float] = {}
    ci: dict[str, tuple[float, float]] = {}
    for name, (section, key) in {**_DAHL_FROM_FIT, "force_offset": ("stage", "offset_N")}.items():
        e = ps.get(name)
        if e is None and name == "force_offset":
            e = ps.get("offset")
        if e is None:
            if name in ("viscous", "force_offset"):
                vals[key] = 0.0
                continue
            raise NiasaError(f"{where}: field 'parameters.{name}' is missing")
        if not isinstance(e, Mapping):
            raise NiasaError(f"{where}: field 'parameters.{name}' must be an object with 'value', got {e!r}")
        vals[key] = _number(f"{where}: field 'parameters.{name}.value'", e.get("value"), positive=key in _POSITIVE)
        iv = _interval(f"{where}: field 'parameters.{name}.ci95'", e.get("ci95"))
        if iv is not None and not e.get("fixed"):
            ci[key] = iv
    return {"model": "dahl", "friction": {"sigma_N_per_m": vals["sigma_N_per_m"], "f_c_N": vals["f_c_N"]},
            "mass_kg": vals["mass_kg"], "viscous_Ns_per_m": vals["viscous_Ns_per_m"], "offset_N": vals["offset_N"], "ci95": ci}


def _load(path: str | os.PathLike[str]) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise NiasaError(f"plant file '{path}' not found; create it with `niasa identify LOG.mcap --out {path}`") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise NiasaError(f"plant file '{path}' cannot be read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise NiasaError(f"plant file '{path}' is not valid JSON: {exc}") from None


def read_plants(source: str | os.PathLike[str] | Mapping[str, Any], *, pooled: bool = False) -> list[Plant]:
    """The plants of an identify output (a path or the loaded dict): one per log, or the pooled one.

    Args:
        source: ``nominal.json`` written by ``niasa identify`` (or ``identification.identify(...).document``).
        pooled: take the document's ``pooled`` entry (``identify --pooled``) instead of the per-log fits.

    Raises NiasaError (one line naming the file and the field) for a missing file, bad JSON or a
    missing / non-numeric field.
    """
    name = "<dict>" if isinstance(source, Mapping) else os.fspath(source)
    doc = source if isinstance(source, Mapping) else _load(source)
    where = f"plant file '{name}'"
    if not isinstance(doc, Mapping):
        raise NiasaError(f"{where} must hold a JSON object (the output of `niasa identify`), got {type(doc).__name__}")
    nom_block = doc.get("nominal")
    nom: Mapping[str, Any] = nom_block if isinstance(nom_block, Mapping) else {}
    usable, reason = bool(nom.get("usable", True)), str(nom.get("reason", ""))
    if "logs" in doc:
        if pooled:
            if not isinstance(doc.get("pooled"), Mapping):
                raise NiasaError(f"{where} has no 'pooled' fit; rerun `niasa identify LOG... --pooled` or use the per-log fits")
            entries = [(f"{name}[pooled]", doc["pooled"])]
        else:
            if not isinstance(doc["logs"], list) or not doc["logs"]:
                raise NiasaError(f"{where}: field 'logs' must be a non-empty list of fitted entries")
            entries = [(f"{name}[log {i}]", e) for i, e in enumerate(doc["logs"])]
            usable, reason = True, ""  # the nominal block judges the pooled fit, not each log
    else:
        entries = [(name, doc)]
    plants = []
    for src, entry in entries:
        if not isinstance(entry, Mapping):
            raise NiasaError(f"{where}: {src} must be a fitted entry (an object), got {entry!r}")
        here = where if src == name else f"{where} ({src})"
        block = (nom if "logs" not in doc and isinstance(nom.get("friction"), Mapping) else
                 entry["nominal"] if isinstance(entry.get("nominal"), Mapping) and isinstance(entry["nominal"].get("friction"), Mapping)
                 else None)
        if block is None:
            fields = _from_fit_entry(here, entry)
        else:
            fields = _from_models_block(here, block)
            if "offset_N" not in (block.get("stage") or {}):  # the offset of the fit (identify --models has none in its block)
                off = (entry.get("parameters") or {}).get("force_offset") or (entry.get("parameters") or {}).get("offset")
                if isinstance(off, Mapping):
                    fields["offset_N"] = _number(f"{here}: field 'parameters.force_offset.value'", off.get("value"))
                    iv = _interval(f"{here}: field 'parameters.force_offset.ci95'", off.get("ci95"))
                    if iv is not None:
                        fields["ci95"]["offset_N"] = iv
        plants.append(Plant(source=src, usable=usable, reason=reason, **fields))
    return plants


def read_plant(source: str | os.PathLike[str] | Mapping[str, Any]) -> Plant:
    """The one plant of a single-log identify output (several logs: its pooled fit)."""
    doc = source if isinstance(source, Mapping) else _load(source)
    if isinstance(doc, Mapping) and "logs" in doc:
        return read_plants(doc, pooled=True)[0]
    return read_plants(doc if isinstance(source, Mapping) else source)[0]


def _spread_spec(key: str, values: Sequence[float], sds: Sequence[float]) -> Any:
    """A number, or a clipped normal with the mixture's mean and variance (see the module docstring)."""
    n = len(values)
    mean = sum(values) / n
    var = sum((v - mean) ** 2 for v in values) / n + sum(s * s for s in sds) / n
    lo_phys = 0.0 if key == "viscous_Ns_per_m" else None
    if key == "viscous_Ns_per_m":
        mean = max(mean, 0.0)
    if var <= 0:
        return mean
    std = math.sqrt(var)
    lo, hi = mean - CLIP_STD * std, mean + CLIP_STD * std
    if key in _POSITIVE:
        lo = max(lo, 1e-3 * mean)  # a positive quantity stays positive
    if lo_phys is not None:
        lo = max(lo, lo_phys)
    return {"dist": "normal", "mean": mean, "std": std, "low": lo, "high": hi}


def fleet_overrides(plants: Sequence[Plant], spread: str = "ci") -> dict[str, dict[str, Any]]:
    """The ``stage`` and ``friction`` study sections for one plant or a fleet of per-log plants.

    With one plant and ``spread="ci"``: a normal per interval (std = half-width / 1.96).  With
    several: per quantity the normal with the mixture's mean and variance over the plants (their
    intervals included when ``spread="ci"``).  ``spread="none"``: point values (several plants:
    only the between-plant spread).
    """
    if spread not in SPREADS:
        raise NiasaError(f"--plant-spread must be one of {', '.join(SPREADS)}, got {spread!r}")
    if not plants:
        raise NiasaError("no plant given")
    models = {p.model for p in plants}
    if len(models) != 1:
        raise NiasaError(f"the plants have different friction models ({', '.join(sorted(models))}); "
                         "a fleet needs one model form: run `niasa identify --models` with the same model on every log")
    keys = sorted({k for p in plants for k in p.friction} | {"mass_kg", "viscous_Ns_per_m"})
    out: dict[str, dict[str, Any]] = {"stage": {}, "friction": {"model": plants[0].model}}
    for key in keys:
        section = "friction" if key in FRICTION_KEYS else "stage"
        values = [float(p.values().get(key, _config.DEFAULTS[section][key])) for p in plants]
        if key == "elements":
            if len(set(values)) != 1:
                raise NiasaError(f"the plants have different Maxwell-slip element counts {sorted(set(values))}; a fleet needs one")
            out[section][key] = int(values[0])
            continue
        random = (section, key) in _config.RANDOM_KEYS
        sds = [((p.ci95[key][1] - p.ci95[key][0]) / (2 * Z95) if spread == "ci" and key in p.ci95 else 0.0) for p in plants]
        if not random:  # a point value: the study cannot draw it per trial
            out[section][key] = sum(values) / len(values)
        else:
            out[section][key] = _spread_spec(key, values, sds)
    return out


def with_plant(study: Any, plant: Any, spread: str = "ci", *, pooled: bool = False, allow_unusable: bool = False) -> Any:
    """``study`` with the identified plant(s) as its simulated stage (see :meth:`niasa_jax.Study.with_plant`).

    A fit the identifier marked not usable is refused with its reason (one line) unless
    ``allow_unusable`` (``niasa montecarlo --plant`` simulates it with a warning instead)."""
    plants = as_plants(plant, pooled=pooled)
    if not allow_unusable:
        for p in plants:
            if not p.usable:
                raise NiasaError(f"{p.source}: the identifier marked this fit not usable ({p.reason}); "
                                 "pass allow_unusable=True to simulate it anyway")
    return study.replace(**fleet_overrides(plants, spread))


def _identify_document(obj: Any) -> Mapping[str, Any] | None:
    """The JSON document of an ``identification.Identification`` (duck-typed: this package does not
    import ``identification``), else None."""
    doc = getattr(obj, "document", None)
    return doc if isinstance(doc, Mapping) and not isinstance(obj, Mapping) else None


def nominal_of(source: Any) -> dict[str, float]:
    """σ̂ and F̂_C for the controller from ``niasa identify``'s result: a ``nominal.json`` path, its
    loaded dict or an ``identification.Identification``; an unusable fit is refused with its reason."""
    if isinstance(source, (str, os.PathLike)):
        return read_nominal(source)
    doc = _identify_document(source)
    if doc is None and isinstance(source, Mapping):
        doc = source
    if doc is None:
        raise NiasaError("a nominal model must be a nominal.json path, its loaded dict or an identification.Identification, "
                         f"got {type(source).__name__}")
    return _nominal_block(doc, "the identify result")


def as_plants(plant: Any, *, pooled: bool = False) -> list[Plant]:
    """A :class:`Plant`, a path, an identify document, or a list of these -> a flat list of plants."""
    if isinstance(plant, Plant):
        return [plant]
    doc = _identify_document(plant)
    if doc is not None:
        return read_plants(doc, pooled=pooled)
    if isinstance(plant, (str, os.PathLike, Mapping)):
        return read_plants(plant, pooled=pooled)
    if isinstance(plant, Sequence):
        return [p for item in plant for p in as_plants(item, pooled=pooled)]
    raise NiasaError("a plant must be a nominal.json path, an identify document, an identification.Identification "
                     f"or a niasa_jax.config.plant.Plant, got {type(plant).__name__}")


def read_nominal(path: str | os.PathLike[str]) -> dict[str, float]:
    """σ̂ and F̂_C (``sigma_hat_N_per_m``, ``f_c_hat_N``) from a nominal.json written by ``niasa
    identify`` (``--nominal``); refuses unusable fits (one line naming the file and the field)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise NiasaError(f"nominal file '{path}' not found; create it with `niasa identify LOG.mcap --out {path}`") from None
    except json.JSONDecodeError as exc:
        raise NiasaError(f"nominal file '{path}' is not valid JSON: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:  # a folder, no permission, not text
        raise NiasaError(f"nominal file '{path}' cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    return _nominal_block(data, f"nominal file '{path}'")


def _nominal_block(data: Any, what: str) -> dict[str, float]:
    """The controller's σ̂, F̂_C from an identify document's ``nominal`` block (``what`` names it)."""
    nom = data.get("nominal") if isinstance(data, Mapping) else None
    if not isinstance(nom, Mapping):
        raise NiasaError(f"{what} has no 'nominal' block; expected the output of `niasa identify`")
    if not nom.get("usable", False):
        raise NiasaError(f"{what} is marked not usable ({nom.get('reason', 'no reason given')}); "
                         "fix the fit or set controller.sigma_hat_N_per_m / f_c_hat_N in a --config file")
    out = {}
    for key in ("sigma_hat_N_per_m", "f_c_hat_N"):
        v = nom.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 and math.isfinite(v)):
            raise NiasaError(f"{what}: field 'nominal.{key}' must be a positive number, got {v!r}")
        out[key] = float(v)
    return out


def with_plants(study: Any, paths: Sequence[str | os.PathLike[str]], spread: str, pooled: bool,
                warn: Any = None) -> tuple[Any, dict[str, Any]]:
    """The study on the identified plant(s) of ``paths`` (``--plant``), and the JSON's ``plant``
    block (what was simulated).  A fit the identifier marked not usable is simulated anyway, with a
    warning through ``warn`` (default: a ``niasa: warning:`` line on stderr)."""
    import sys

    if warn is None:
        def warn(msg: str) -> None:
            print(f"niasa: warning: {msg}", file=sys.stderr)

    plants = as_plants([str(p) for p in paths], pooled=pooled)
    for p in plants:
        if not p.usable:
            warn(f"{p.source}: the identifier marked this fit not usable ({p.reason}); simulating it anyway")
    sections = fleet_overrides(plants, spread)
    fleet = ("one plant" if len(plants) == 1 else
             f"{len(plants)} per-log fits: per quantity a normal with the mean and variance of the mixture over the logs "
             "(correlations between quantities across logs are not kept)")
    return study.replace(**sections), {"files": [str(p) for p in paths], "spread": spread, "pooled": pooled, "fleet": fleet,
                                       "plants": [p.to_dict() for p in plants], "simulated": sections}
