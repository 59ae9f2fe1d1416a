"""Any FMI 2.0 co-simulation FMU as a unit of the master (through fmpy).

The model description is read when the unit is made (so that connections can be checked
before anything runs); the FMU is instantiated in ``setup``. Value references are resolved
once, and values move through preallocated ctypes arrays, one ``fmi2SetReal``/``GetReal``
(and Integer, Boolean) call a step for all of a type.
"""

from __future__ import annotations

import collections
import hashlib
import os
import sys
import zipfile
from collections.abc import Mapping
from pathlib import Path

from .units import UnitFailure

#: FMI types that the unit moves; String inputs/outputs are refused.
TYPES = ("Real", "Integer", "Boolean")


class FmuError(ValueError):
    """An FMU cannot be used (a missing or corrupt file, not co-simulation, a bad
    parameter): the message is one line."""


def read_description(path: str | os.PathLike, name: str):
    """The model description of an FMU file, with one-line errors."""
    from fmpy import read_model_description

    path = Path(path)
    if not path.exists():
        raise FmuError(f"unit '{name}': no FMU at {path}")
    if path.is_dir():
        raise FmuError(f"unit '{name}': {path} is a folder, not an FMU file")
    if not zipfile.is_zipfile(path):
        raise FmuError(f"unit '{name}': {path} is not an FMU (not a zip archive)")
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as e:  # fmpy raises plain Exceptions, lxml its own
        text = " ".join(str(e).split()) or type(e).__name__
        raise FmuError(f"unit '{name}': {path} is not a valid FMU: {text}") from None
    if md.fmiVersion != "2.0":
        raise FmuError(f"unit '{name}': {path} is FMI {md.fmiVersion}; FMI 2.0 co-simulation "
                       "FMUs are supported")
    if md.coSimulation is None:
        raise FmuError(f"unit '{name}': {path} is not a co-simulation FMU (it offers model "
                       "exchange only)")
    return md


def _convert(var, value, unit_name):
    t = var.type
    try:
        if t == "Real":
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError
            return float(value)
        if t in ("Integer", "Enumeration"):
            if isinstance(value, bool) or not (isinstance(value, int)
                                               or (isinstance(value, float)
                                                   and value.is_integer())):
                raise TypeError
            return int(value)
        if t == "Boolean":
            if not isinstance(value, bool | int) or value not in (0, 1):
                raise TypeError
            return bool(value)
        if t == "String":
            if not isinstance(value, str):
                raise TypeError
            return value
    except TypeError:
        raise FmuError(f"unit '{unit_name}': parameter {var.name} is {t}, got "
                       f"{value!r}") from None
    raise FmuError(f"unit '{unit_name}': parameter {var.name} has unsupported type {t}")


def _start(v):
    """A variable's start value as a Python value (0 when it has none)."""
    s = v.start
    if v.type == "Boolean":
        return s in ("true", "1") if s is not None else False
    if v.type in ("Integer", "Enumeration"):
        return int(s) if s is not None else 0
    if v.type == "String":
        return s or ""
    return float(s) if s is not None else 0.0


def _forget_pythonfmu_module(unzipdir: Path) -> bool:
    """An FMU made with pythonfmu (0.7) imports its slave module into the hosting Python
    and, once freed, leaves a husk of it in sys.modules: the next instance of an FMU with
    that module name, in the same process, then fails to instantiate. Forget the module
    before instantiating, so that the FMU imports its own. True for a pythonfmu FMU.

    pythonfmu 0.7's runtime has a further fault that no host can work around: after some
    ten instantiations in one process (of one FMU or several) the interpreter's memory is
    corrupted. ``quadcosim run`` instantiates each unit once per process."""
    marker = unzipdir / "resources" / "slavemodule.txt"
    if not marker.is_file():
        return False
    sys.modules.pop(marker.read_text().strip(), None)
    return True


def _content_key(path: Path) -> str:
    """A key of the FMU file's bytes (tools keep a GUID across rebuilds of changed code)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


class FmuUnit:
    """A co-simulation FMU as a stepped unit.

    Parameters
    ----------
    name : the unit's (and the FMU instance's) name
    path : the .fmu file
    parameters : start values by variable name (parameters, or inputs' start values)
    """

    feedthrough = False

    def __init__(self, name: str, path: str | os.PathLike,
                 parameters: Mapping[str, object] | None = None):
        self.name = name
        self.path = Path(path)
        self.md = md = read_description(self.path, name)
        self.variables = {v.name: v for v in md.modelVariables}
        ins = [v for v in md.modelVariables if v.causality == "input"]
        outs = [v for v in md.modelVariables if v.causality == "output"]
        self.INPUTS = tuple(v.name for v in ins)
        self.OUTPUTS = tuple(v.name for v in outs)
        #: variable name -> FMI type, for the connection checks
        self.TYPES = {v.name: ("Integer" if v.type == "Enumeration" else v.type)
                      for v in ins + outs}
        self.parameters = {}
        settable = {n: v for n, v in self.variables.items()
                    if v.causality in ("parameter", "input")
                    and v.variability not in ("constant",)}
        for key, value in (parameters or {}).items():
            if key not in settable:
                kind = (f"is {self.variables[key].causality}" if key in self.variables
                        else "is no variable of it")
                raise FmuError(f"unit '{name}': parameter {key!r} {kind}; its parameters: "
                               + ", ".join(n for n, v in settable.items()
                                           if v.causality == "parameter"))
            self.parameters[key] = _convert(settable[key], value, name)

        self.inputs = [self.parameters.get(v.name, _start(v)) for v in ins]
        self.outputs = [_start(v) for v in outs]
        self._ins, self._outs = ins, outs
        self._slave = None
        self._keep_library = False
        self.messages: collections.deque[str] = collections.deque(maxlen=10)

    # ---- FMI -----------------------------------------------------------------------
    def _fail(self, t, what, e):
        detail = "; ".join(list(self.messages)[-3:]) or str(e) or type(e).__name__
        raise UnitFailure(self.name, t, f"{what} failed: {detail}") from e

    def setup(self, t0: float) -> None:
        from fmpy.fmi2 import (
            FMU2Slave,
            fmi2Boolean,
            fmi2Integer,
            fmi2Real,
            fmi2ValueReference,
        )

        from quadcosim.fmu.plant import fmi2_callbacks, unpacked

        md = self.md
        try:
            target = unpacked(self.path, key=_content_key(self.path))
            self._slave = FMU2Slave(guid=md.guid, unzipDirectory=str(target),
                                    modelIdentifier=md.coSimulation.modelIdentifier,
                                    instanceName=self.name)
        except Exception as e:
            self._slave = None
            raise UnitFailure(self.name, t0, f"cannot load {self.path}: {e}") from e

        def logger(env, name, status, category, message):
            if status >= 1:  # warnings and errors, for the failure's message
                self.messages.append(" ".join(message.decode("utf-8", "replace").split()))

        self._callbacks = cb = fmi2_callbacks(logger)  # alive while the instance is
        self._keep_library = _forget_pythonfmu_module(target)
        s = self._slave
        try:
            # logging on: some FMUs (pythonfmu's) log their errors only then
            s.instantiate(callbacks=cb, loggingOn=True)
            s.setupExperiment(startTime=t0)
            s.enterInitializationMode()
            self._set_by_name(self.parameters)
            s.exitInitializationMode()
        except Exception as e:
            self._free()
            self._fail(t0, "initialization", e)

        def arrays(vars_, kinds):
            groups = []
            for kind, ctype in kinds:
                idx = [i for i, v in enumerate(vars_)
                       if (v.type if v.type != "Enumeration" else "Integer") == kind]
                if idx:
                    vr = (fmi2ValueReference * len(idx))(*[vars_[i].valueReference
                                                            for i in idx])
                    groups.append((kind, idx, vr, (ctype * len(idx))()))
            return groups

        kinds = (("Real", fmi2Real), ("Integer", fmi2Integer), ("Boolean", fmi2Boolean))
        self._in_groups = arrays(self._ins, kinds)
        self._out_groups = arrays(self._outs, kinds)
        self._fns = {"Real": (s.fmi2SetReal, s.fmi2GetReal),
                     "Integer": (s.fmi2SetInteger, s.fmi2GetInteger),
                     "Boolean": (s.fmi2SetBoolean, s.fmi2GetBoolean)}
        try:
            self._get()
        except Exception as e:
            self._fail(t0, "fmi2GetReal", e)

    def _set_by_name(self, values: Mapping[str, object]) -> None:
        s = self._slave
        for name, value in values.items():
            v = self.variables[name]
            vr = [v.valueReference]
            if v.type == "Real":
                s.setReal(vr, [value])
            elif v.type in ("Integer", "Enumeration"):
                s.setInteger(vr, [value])
            elif v.type == "Boolean":
                s.setBoolean(vr, [value])
            else:
                s.setString(vr, [value])

    def _get(self) -> None:
        out, comp, fns = self.outputs, self._slave.component, self._fns
        for kind, idx, vr, buf in self._out_groups:
            status = fns[kind][1](comp, vr, len(idx), buf)
            if status > 1:
                raise RuntimeError(f"fmi2Get{kind} returned status {status}")
            if kind == "Boolean":
                for j, i in enumerate(idx):
                    out[i] = bool(buf[j])
            elif len(idx) == len(out):
                out[:] = buf[:]
            else:
                for j, i in enumerate(idx):
                    out[i] = buf[j]

    def do_step(self, k: int, t: float, h: float) -> None:
        comp, fns, inp = self._slave.component, self._fns, self.inputs
        try:
            for kind, idx, vr, buf in self._in_groups:
                if len(idx) == len(inp):
                    buf[:] = inp
                else:
                    for j, i in enumerate(idx):
                        buf[j] = inp[i]
                status = fns[kind][0](comp, vr, len(idx), buf)
                if status > 1:
                    raise RuntimeError(f"fmi2Set{kind} returned status {status}")
            status = self._slave.fmi2DoStep(comp, t, h, 1)
            if status > 1:
                raise RuntimeError(f"fmi2DoStep returned status {status}")
            self._get()
        except Exception as e:
            self._fail(t, "step", e)

    def _free(self) -> None:
        s, self._slave = self._slave, None
        if s is None:
            return
        try:
            s.terminate()
        except Exception:  # noqa: S110 - the instance is freed whatever terminate says
            pass
        try:
            if self._keep_library:
                # a pythonfmu library stays loaded: unloading it (dlclose) while the
                # Python it started runs on crashes the host, at once or later
                s.fmi2FreeInstance(s.component)
            else:
                s.freeInstance()
        except Exception:  # noqa: S110
            pass

    def terminate(self) -> None:
        self._free()
