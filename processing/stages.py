"""The chain's stages, once: what each needs, what it makes and which configuration it reads.

:mod:`processing.pipeline` runs :data:`STAGES` in order on every flight;
:mod:`processing.diagnostics.flight_chain` reruns the ``rerun_by_loop`` ones under each
configuration the closed loop probes, and reuses a stage's output when nothing it depends on
changed.

What a stage depends on is measured, not only declared: while a stage runs its configuration
records every field it reads (:func:`traced`), and the stage's cached output is reused only
for a configuration that agrees on every one of those fields (and whose upstream stages'
outputs are the same). A stage that starts reading a new field is thus never served stale
output; a read outside the stage's declared ``reads`` is logged, and the registry's test
keeps the declarations true.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import json
import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stage:
    """One stage of the chain.

    ``function`` is ``"module:name"`` of a callable taking a FlightState; ``needs_product``
    and ``needs_stream`` are the inputs without which it is skipped; ``uses`` the earlier
    stages whose products it reads when they are there; ``outputs`` the product, residual
    and report keys it writes; ``reads`` the configuration fields it reads (``gps1_m``,
    ``probe.a0_deg``, ``model.gps_lag``; a whole table as ``imu``).
    """

    name: str
    function: str
    needs_product: str | None
    needs_stream: str | None
    uses: tuple[str, ...]
    outputs: tuple[str, ...]
    reads: tuple[str, ...]
    #: the closed loop reruns it per probed configuration (its products feed the residuals)
    rerun_by_loop: bool = False

    def load(self):
        """The stage's function (imported on first use: stages pull in numba kernels)."""
        module, name = self.function.split(":")
        return getattr(importlib.import_module(module), name)


_NAV_MODEL = tuple(f"model.{e}" for e in (
    "gyro_bias", "gyro_cross_axis", "accel_bias", "accel_cross_axis", "gps_lag",
    "antenna_lever_arm", "second_order_attitude", "cycle_slips", "wing_flex"))

STAGES: tuple[Stage, ...] = (
    Stage("navigation", "processing.navigation.stage:navigation_stage", None, "imu", (),
          ("products.navigation", "products.attitude_fix", "residuals.filter1_innovations",
           "residuals.filter2_innovations", "report.navigation"),
          # pass 1's flexure filter takes the wing's bending out of the antennas' velocities
          ("gps1_m", "gps2_m", "imu", "phase_sign", "align_to_carrier_phase", "inertial_samples",
           "source",
           "probe_m", "probe.accel_roll_deg", "wing", "tas_min_ms", "model.adp_time_offset",
           "model.probe_lever_arm") + _NAV_MODEL,
          rerun_by_loop=True),
    Stage("flexure", "processing.flexure:flex_stage", "navigation", "adp_accel",
          ("navigation",),
          ("products.flex", "residuals.flex_innovations", "report.flex"),
          ("probe_m", "probe.accel_roll_deg", "model.wing_flex", "model.adp_time_offset",
           "model.probe_lever_arm", "wing", "tas_min_ms", "inertial_samples"),
          rerun_by_loop=True),
    Stage("temperature", "processing.temperature:temperature_stage", None, "adp",
          ("navigation",),
          ("products.temperature", "residuals.temperature_calibration", "report.temperature"),
          ("temperature", "model.recovery_factor", "model.housing_lag",
           "model.adp_time_offset"), rerun_by_loop=True),
    Stage("wind", "processing.wind_product:wind_stage", "navigation", "adp",
          ("navigation", "flexure", "temperature"),
          ("products.wind", "report.wind"),
          ("probe", "probe_m", "temperature.recovery", "tas_min_ms", "model.wing_flex",
           "model.probe_alpha_offset", "model.probe_beta_offset", "model.probe_lever_arm",
           "model.adp_time_offset", "wing.dihedral_deg"), rerun_by_loop=True),
    Stage("turbulence", "processing.turbulence:turbulence_stage", "wind", None, ("wind",),
          ("documents.turbulence", "report.turbulence"), ()),
    Stage("radiosonde", "processing.radiosonde:radiosonde_stage", "temperature", None,
          ("temperature", "navigation"), ("documents.radiosonde", "report.radiosonde"), ()),
)


def stage(name: str) -> Stage:
    """The registry entry of a stage by name."""
    for s in STAGES:
        if s.name == name:
            return s
    raise KeyError(f"no stage {name!r}; stages: {', '.join(s.name for s in STAGES)}")


# ------------------------------------------------------------------ configuration reads


class _ReadLog:
    """The configuration fields read during one stage run."""

    def __init__(self):
        self.paths: set[str] = set()


def _whole_view(name: str):
    """A dict method that logs the whole table as read."""

    def view(self):
        self._whole()
        return getattr(dict, name)(self)

    return view


class _TracedDict(dict):
    """A dict (``model``, ``imu``) that logs the keys read; iterating it reads it all."""

    def __init__(self, data=(), prefix: str = "", log_: _ReadLog | None = None):
        super().__init__(data)
        # dataclasses.asdict rebuilds dicts by their type from pairs alone: no log then
        self._prefix, self._log = prefix, log_ or _ReadLog()

    def _read(self, key):
        self._log.paths.add(f"{self._prefix}.{key}" if self._prefix == "model" else
                            self._prefix)

    def __getitem__(self, key):
        self._read(key)
        return super().__getitem__(key)

    def get(self, key, default=None):
        self._read(key)
        return super().get(key, default)

    def __contains__(self, key):
        self._read(key)
        return super().__contains__(key)

    def _whole(self):
        self._log.paths.add(self._prefix)

    def __iter__(self):
        self._whole()
        return super().__iter__()

    def __len__(self):
        self._whole()
        return super().__len__()

    keys, items, values = (_whole_view(n) for n in ("keys", "items", "values"))

    def __deepcopy__(self, memo):
        self._whole()
        return {k: copy.deepcopy(v, memo) for k, v in dict.items(self)}


def _traced_class(cls, prefix: str):
    """A subclass of a configuration dataclass that logs its field reads."""
    names = {f.name for f in dataclasses.fields(cls)}

    def getattribute(self, name):
        value = object.__getattribute__(self, name)
        if name in names:
            log_ = object.__getattribute__(self, "_read_log")
            if not (dataclasses.is_dataclass(value) or isinstance(value, _TracedDict)):
                log_.paths.add(f"{prefix}{name}")
        return value

    return type(f"Traced{cls.__name__}", (cls,), {"__getattribute__": getattribute})


def traced(config) -> tuple[object, _ReadLog]:
    """A copy of an AircraftConfig that logs each field read into the returned log.

    Nested dataclasses (``probe``, ``temperature``) log their own fields as
    ``probe.a0_deg``; the ``model`` table logs per effect; other tables as a whole.
    """
    log_ = _ReadLog()

    def wrap(obj, prefix):
        out = copy.copy(obj)
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                v = wrap(v, f"{prefix}{f.name}.")
            elif isinstance(v, dict):
                v = _TracedDict(v, f"{prefix}{f.name}", log_)
            object.__setattr__(out, f.name, v)
        object.__setattr__(out, "_read_log", log_)
        out.__class__ = _traced_class(type(obj), prefix)
        return out

    return wrap(config, ""), log_


_MISSING = "<absent>"


def read_value(config, path: str) -> str:
    """Canonical text of one configuration field (``probe.a0_deg``, ``model.gps_lag``)."""
    head, _, rest = path.partition(".")
    obj = getattr(config, head, _MISSING)
    if rest:
        obj = obj.get(rest, _MISSING) if isinstance(obj, dict) else getattr(obj, rest,
                                                                            _MISSING)
    return json.dumps(_jsonable(obj), sort_keys=True, default=str)


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def undeclared_reads(st: Stage, paths: set[str]) -> set[str]:
    """Fields a stage read that its registry entry does not declare (a field of a declared
    table counts as declared)."""
    declared = set(st.reads)
    return {p for p in paths if p not in declared and p.split(".")[0] not in declared}
