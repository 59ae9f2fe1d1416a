"""A thin, fast handle on the Quadrotor FMU in Co-Simulation, through fmpy.

Names are resolved to value references once; values move as lists. The FMU's log
messages are collected, so that a failed call raises :class:`PlantError` carrying the
FMU's own explanation (which names the variable), instead of a bare status code.

>>> with Plant(params={"z0": 1.0}) as plant:          # doctest: +SKIP
...     plant.set_inputs([654.0] * 4)
...     plant.step(1 / 14)
...     z, = plant.get(["z"])
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from .build import build_fmu, cache_dir
from .variables import BOOLEANS, REALS, value_references

MOTOR_INPUTS = ("w1_cmd", "w2_cmd", "w3_cmd", "w4_cmd")
_VRS = value_references()
_REAL_NAMES = {v.name for v in REALS}
_BOOL_NAMES = {v.name for v in BOOLEANS}


_EXCHANGE_CALLS = ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal")
_native: tuple | None = None  # (qc_exchange or None, why not, the library), once loaded


def native_exchange():
    """(``qc_exchange`` of fmu/c/exchange.c loaded, None), or (None, why it cannot be had):
    built on the first call in a process (:func:`quadcosim.fmu.build.build_exchange`,
    cached like the FMU), then kept."""
    global _native
    if _native is None:
        import ctypes

        from .build import BuildError, build_exchange

        try:
            lib = ctypes.CDLL(str(build_exchange()))
            _native = (lib._FuncPtr(("qc_exchange", lib)), None, lib)
        except (BuildError, OSError, AttributeError) as e:
            _native = (None, f"{type(e).__name__}: {e}", None)
    return _native[:2]


@functools.cache
def _exchange_step_type():
    """The ctypes Structure of fmu/c/exchange.c's qc_exchange_t (made on first use)."""
    import ctypes

    class ExchangeStep(ctypes.Structure):
        _fields_ = [("set_real", ctypes.c_void_p), ("do_step", ctypes.c_void_p),
                    ("get_real", ctypes.c_void_p), ("component", ctypes.c_void_p),
                    ("set_vrs", ctypes.c_void_p), ("n_set", ctypes.c_size_t),
                    ("set_values", ctypes.c_void_p), ("get_vrs", ctypes.c_void_p),
                    ("n_get", ctypes.c_size_t), ("get_values", ctypes.c_void_p)]

    return ExchangeStep


class PlantError(RuntimeError):
    """An FMI call on the plant failed; the message is the FMU's own."""

    def __init__(self, function: str, messages: Sequence[str]):
        self.function = function
        self.messages = list(messages)
        detail = "; ".join(self.messages) or "no message from the FMU"
        super().__init__(f"{function} failed: {detail}")


def unpacked(fmu: str | os.PathLike, key: str | None = None) -> Path:
    """Extract an FMU once into the cache, atomically (safe when processes race), keyed by
    its file name and ``key`` (without one, the file's size and time, unless the file is
    a hash-named one of the cache)."""
    fmu = Path(fmu).absolute()
    target = cache_dir() / "unpacked" / fmu.stem
    if key is not None:
        target = target.with_name(f"{fmu.stem}-{key}")
    elif fmu.parent != cache_dir():  # not a hash-named cache file: key by content too
        st = fmu.stat()
        target = target.with_name(f"{fmu.stem}-{st.st_size}-{st.st_mtime_ns}")
    if not (target / "modelDescription.xml").exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=".unpack-"))
        with zipfile.ZipFile(fmu) as z:
            z.extractall(tmp)
        try:
            os.replace(tmp, target)
        except OSError:  # another process got there first
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def identity(model_description: str | os.PathLike) -> tuple[str, str]:
    """(guid, Co-Simulation model identifier) of a modelDescription.xml: what instantiation
    needs. The file is read up to its CoSimulation element only (fmpy's
    read_model_description builds the whole description, about 10 ms, for two strings),
    once per file, size and modification time (0.5 ms and a thousand objects a plant)."""
    st = os.stat(model_description)
    return _identity(os.fspath(model_description), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _identity(model_description: str, size: int, mtime_ns: int) -> tuple[str, str]:
    import xml.etree.ElementTree as ET

    guid = None
    with open(model_description, "rb") as f:  # closed on the early return too
        for _, el in ET.iterparse(f, events=("start",)):
            if el.tag == "fmiModelDescription":
                guid = el.get("guid")
            elif el.tag == "CoSimulation":
                if guid is None or not el.get("modelIdentifier"):
                    break
                return guid, el.get("modelIdentifier")
    raise ValueError(f"{model_description}: not an FMI 2.0 Co-Simulation model description "
                     "(no guid or CoSimulation modelIdentifier)")


def fmi2_callbacks(logger):
    """The FMI 2 callback functions of an instance: ``logger(env, name, status, category,
    message)`` (the FMU's formatted message, as bytes), and the C allocator. Keep the
    returned struct alive while the instance exists."""
    from fmpy.fmi2 import (
        calloc,
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
        free,
    )

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    return cb


def resolve(names: Iterable[str]) -> list[int]:
    """Value references of Real variables, with an error that lists the valid names."""
    out = []
    for n in names:
        if n not in _REAL_NAMES:
            raise KeyError(f"the Quadrotor FMU has no Real variable {n!r}; "
                           f"valid names: {', '.join(sorted(_REAL_NAMES))}")
        out.append(_VRS[n])
    return out


#: Loaded FMU libraries with no instance, by (unpacked folder, guid, model identifier):
#: fmpy FMU2Slave objects whose instance was freed but whose shared library was kept
#: loaded, each with its FMI functions looked up. A new Plant of the same unpacked FMU
#: takes one instead of loading the library and its functions again (1 ms a plant). An
#: unpacked folder never changes (fmu.plant.unpacked), and the FMU keeps no state outside
#: its instances (fmu/c has no variables at file scope), so a new instance on a kept
#: library starts as on a fresh one.
_IDLE: dict[tuple[str, str, str], list] = {}
#: Idle libraries kept per FMU (as many as plants were closed at once, up to this).
MAX_IDLE = 4


def _slave_key(slave) -> tuple[str, str, str]:
    """A loaded FMU's key in ``_IDLE``, from what fmpy keeps of it."""
    return slave.unzipDirectory, slave.guid, slave.modelIdentifier


def _take_slave(unzipdir: Path, guid: str, model_identifier: str, instance_name: str):
    from fmpy.fmi2 import FMU2Slave

    try:
        slave = _IDLE.get((str(unzipdir), guid, model_identifier), []).pop()
    except IndexError:
        slave = FMU2Slave(guid=guid, unzipDirectory=str(unzipdir),
                          modelIdentifier=model_identifier, instanceName=instance_name)
    slave.instanceName = instance_name
    return slave


def _give_back(slave) -> None:
    """A slave whose instance is freed (or was never made): kept for the next plant, or
    its library unloaded when enough are kept."""
    slave.component = None
    slave.callbacks = None
    idle = _IDLE.setdefault(_slave_key(slave), [])
    if len(idle) < MAX_IDLE:
        idle.append(slave)
    else:
        slave.freeLibrary()


class Plant:
    """The Quadrotor FMU, instantiated for Co-Simulation and initialized.

    Parameters
    ----------
    params : mapping, optional
        Parameter (and input start) values by name, set before initialization.
    fmu : path, optional
        A ``Quadrotor.fmu``; by default the one :func:`build_fmu` returns.
    instance_name : str
        Name of the instance (it appears in the FMU's messages).
    start_time : float
        Time of the first communication point.
    """

    def __init__(self, params: Mapping[str, float] | None = None, *,
                 fmu: str | os.PathLike | None = None, instance_name: str = "plant",
                 start_time: float = 0.0):
        from fmpy.fmi1 import FMICallException

        self._FMICallException = FMICallException
        self.messages: list[str] = []
        self._alive = False
        path = Path(fmu) if fmu is not None else build_fmu()
        unzipdir = unpacked(path)
        guid, model_identifier = identity(unzipdir / "modelDescription.xml")
        self._slave = _take_slave(unzipdir, guid, model_identifier, instance_name)

        def logger(env, name, status, category, message):
            self.messages.append(message.decode("utf-8", "replace"))

        self._callbacks = cb = fmi2_callbacks(logger)  # alive while the instance is
        self._motor_vrs = resolve(MOTOR_INPUTS)
        self.time = start_time
        try:
            self._call("fmi2Instantiate", self._slave.instantiate, callbacks=cb)
        except BaseException:
            _give_back(self._slave)
            raise
        self._alive = True
        try:
            self._call("fmi2SetupExperiment", self._slave.setupExperiment, startTime=start_time)
            self._call("fmi2EnterInitializationMode", self._slave.enterInitializationMode)
            if params:
                self.set(params)
            self._call("fmi2ExitInitializationMode", self._slave.exitInitializationMode)
        except BaseException:
            self.close()
            raise

    def _call(self, name, fn, *args, **kwargs):
        n = len(self.messages)
        try:
            return fn(*args, **kwargs)
        except self._FMICallException as e:
            raise PlantError(name, self.messages[n:]) from e
        except Exception as e:  # fmpy raises a plain Exception when instantiation fails
            if name == "fmi2Instantiate":
                raise PlantError(name, self.messages[n:]) from e
            raise

    def set(self, values: Mapping[str, float]) -> None:
        """Set Real variables (parameters before initialization, inputs any time)."""
        names = list(values)
        self._call("fmi2SetReal", self._slave.setReal, resolve(names),
                   [float(values[n]) for n in names])

    def set_vr(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        """Set Real variables by value reference (resolve once with :func:`resolve`)."""
        self._call("fmi2SetReal", self._slave.setReal, vrs, values)

    def io(self, set_vrs: Sequence[int], get_vrs: Sequence[int]):
        """(setter, getter) over prebuilt ctypes arrays, for a hot loop:
        ``setter(values)`` sets the Reals of set_vrs, ``getter()`` returns those of
        get_vrs as a list."""
        from fmpy.fmi2 import fmi2Real, fmi2ValueReference

        s_vr = (fmi2ValueReference * len(set_vrs))(*set_vrs)
        s_val = (fmi2Real * len(set_vrs))()
        g_vr = (fmi2ValueReference * len(get_vrs))(*get_vrs)
        g_val = (fmi2Real * len(get_vrs))()
        ns, ng = len(set_vrs), len(get_vrs)
        slave = self._slave

        def setter(values):
            s_val[:] = values
            self._call("fmi2SetReal", slave.fmi2SetReal, slave.component, s_vr, ns, s_val)

        def getter():
            self._call("fmi2GetReal", slave.fmi2GetReal, slave.component, g_vr, ng, g_val)
            return g_val[:]

        return setter, getter

    def exchanger(self, set_vrs: Sequence[int], get_vrs: Sequence[int], *,
                  native: bool | None = None):
        """``exchange(values, t_next) -> outputs``: one communication step for a hot loop,
        the same three FMI calls as ``io``'s setter, :meth:`step_to` and ``io``'s getter
        (fmi2SetReal, fmi2DoStep, fmi2GetReal), made straight on the FMU's loaded
        functions over prebuilt arrays: fmpy's wrappers cost a third of a step's time
        around the FMU. A status above fmi2Warning raises PlantError with the FMU's
        messages, as every call of this class does, and the calls after it are not made.

        ``native`` (None: where it can be built) makes the three calls in one call from
        Python, by the master's exchange in C (fmu/c/exchange.c, :func:`native_exchange`),
        through the FMU's own function pointers; each foreign call from Python costs about
        0.3 us. ``native=False`` makes them from Python: fresh pointers to the same symbols
        without ctypes argument types, called with arguments already of the C types (the
        component, the arrays, their lengths as size_t, the times as doubles), which
        spares ctypes a conversion of every argument of every call. Both give the same
        values; ``native=True`` raises PlantError where the C exchange cannot be had."""
        import ctypes

        from fmpy.fmi2 import fmi2Real, fmi2ValueReference

        ns, ng = len(set_vrs), len(get_vrs)
        s_vr, s_val = (fmi2ValueReference * ns)(*set_vrs), (fmi2Real * ns)()
        g_vr, g_val = (fmi2ValueReference * ng)(*get_vrs), (fmi2Real * ng)()
        dll = self._slave.dll

        def raw(name):  # the symbol again, its arguments passed as given (restype int)
            return dll._FuncPtr((name, dll))

        set_real, do_step, get_real = raw("fmi2SetReal"), raw("fmi2DoStep"), raw("fmi2GetReal")
        c = ctypes.c_void_p(self._slave.component)
        c_t, c_h = ctypes.c_double(), ctypes.c_double()
        messages = self.messages
        one_call, why_not = native_exchange() if native is not False else (None, None)
        if native and one_call is None:
            raise PlantError("the C exchange", [why_not])

        if one_call is not None:
            address = ctypes.addressof
            pointers = (ctypes.cast(f, ctypes.c_void_p).value
                        for f in (set_real, do_step, get_real))
            step = _exchange_step_type()(*pointers, c.value, address(s_vr), ns,
                                         address(s_val), address(g_vr), ng, address(g_val))
            step_ref = ctypes.byref(step)

            def exchange(values, t_next):
                n = len(messages)
                s_val[:] = values
                c_t.value, c_h.value = self.time, t_next - self.time
                failed = one_call(step_ref, c_t, c_h)
                if failed:
                    call = failed >> 8  # 1 fmi2SetReal, 2 fmi2DoStep, 3 fmi2GetReal
                    if call == 3:  # the step was made
                        self.time = t_next
                    raise PlantError(_EXCHANGE_CALLS[call - 1], messages[n:])
                self.time = t_next
                return g_val[:]

            exchange.keep = (step, s_vr, g_vr)  # what the C side points to lives as long
            return exchange

        c_ns, c_ng = ctypes.c_size_t(ns), ctypes.c_size_t(ng)
        c_true = ctypes.c_int(1)

        def exchange(values, t_next):
            n = len(messages)
            s_val[:] = values
            if set_real(c, s_vr, c_ns, s_val) > 1:
                raise PlantError("fmi2SetReal", messages[n:])
            c_t.value, c_h.value = self.time, t_next - self.time
            if do_step(c, c_t, c_h, c_true) > 1:
                raise PlantError("fmi2DoStep", messages[n:])
            self.time = t_next
            if get_real(c, g_vr, c_ng, g_val) > 1:
                raise PlantError("fmi2GetReal", messages[n:])
            return g_val[:]

        return exchange

    def set_inputs(self, motors: Sequence[float]) -> None:
        """Set the four motor speed commands w1_cmd..w4_cmd [rad/s]."""
        self._call("fmi2SetReal", self._slave.setReal, self._motor_vrs, list(motors))

    def get(self, names: Sequence[str]) -> list[float]:
        """Current values of Real variables, by name."""
        return self._call("fmi2GetReal", self._slave.getReal, resolve(names))

    def get_vr(self, vrs: Sequence[int]) -> list[float]:
        """Current values of Real variables, by value reference (resolve once)."""
        return self._call("fmi2GetReal", self._slave.getReal, vrs)

    def in_contact(self) -> bool:
        return bool(self._call("fmi2GetBoolean", self._slave.getBoolean,
                               [_VRS["in_contact"]])[0])

    def step(self, h: float) -> None:
        """Advance one communication step of h > 0 seconds."""
        self._call("fmi2DoStep", self._slave.doStep, currentCommunicationPoint=self.time,
                   communicationStepSize=h)
        self.time += h

    def step_to(self, t_next: float) -> None:
        """Advance to the communication point t_next (computed by the caller from an
        integer step count, so that time does not drift)."""
        self._call("fmi2DoStep", self._slave.doStep, currentCommunicationPoint=self.time,
                   communicationStepSize=t_next - self.time)
        self.time = t_next

    def get_state(self):
        return self._call("fmi2GetFMUstate", self._slave.getFMUstate)

    def set_state(self, state, time: float) -> None:
        self._call("fmi2SetFMUstate", self._slave.setFMUstate, state)
        self.time = time

    def free_state(self, state) -> None:
        self._call("fmi2FreeFMUstate", self._slave.freeFMUstate, state)

    def serialize(self, state) -> bytes:
        return bytes(self._call("fmi2SerializeFMUstate", self._slave.serializeFMUstate, state))

    def deserialize(self, data: bytes):
        return self._call("fmi2DeSerializeFMUstate", self._slave.deSerializeFMUstate, data)

    def close(self) -> None:
        """Terminate (if possible) and free the instance, keeping the library loaded for
        the next plant (``_IDLE``); safe to call twice."""
        if not self._alive:
            return
        self._alive = False
        try:
            self._slave.terminate()
        except Exception:
            pass
        self._slave.fmi2FreeInstance(self._slave.component)
        _give_back(self._slave)

    def __enter__(self) -> Plant:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
