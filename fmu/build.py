"""Build the Quadrotor FMU from its C sources with the system C compiler.

The FMU is made on first use and kept in a user cache folder, keyed by a hash of
everything that goes into it (sources, generated header and XML, compiler flags); its
GUID is derived from the same hash, so a changed model can never be mistaken for an old
binary. Two processes building at once are safe: each builds in a private folder and
moves the finished ``.fmu`` into place atomically.

The ``.fmu`` carries ``sources/`` (with ``<SourceFiles>`` in the XML), so other tools can
rebuild it for their platform, e.g. ``fmpy compile Quadrotor.fmu``.
"""

from __future__ import annotations

import hashlib
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path

from . import variables as V

C_DIR = Path(__file__).parent / "c"
SOURCES = ("model.c", "fmi2Functions.c")
HEADERS = ("config.h",)
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
CFLAGS = ("-std=c99", "-O2", "-g", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall", "-Wextra",
          "-Wno-unused-parameter")
MODEL_IDENTIFIER = "Quadrotor"


class BuildError(RuntimeError):
    """The FMU could not be built (no compiler, unsupported platform, compile error)."""


def cache_dir() -> Path:
    """Folder where built FMUs are kept: ``$QUADCOSIM_CACHE_DIR``, else the user cache.

    Always absolute: the FMU's resource location is a file URI made from it, and a
    relative one would change meaning with the working folder."""
    env = os.environ.get("QUADCOSIM_CACHE_DIR")
    if env:
        return Path(env).expanduser().absolute()
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "quadcosim"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "quadcosim"


def _platform() -> tuple[str, str]:
    """(FMI platform folder, shared-library suffix) for this machine."""
    bits64 = sys.maxsize > 2**32
    if sys.platform.startswith("linux") and bits64:
        return "linux64", ".so"
    if sys.platform == "darwin" and bits64:
        return "darwin64", ".dylib"
    raise BuildError(
        f"building the FMU with a plain C compiler is supported on 64-bit Linux and macOS, "
        f"not on {sys.platform} ({platform.machine()}); build the source FMU written by "
        f"'quadcosim fmu build --sources-only' with 'fmpy compile' instead")


def _fmi_header_dir() -> Path:
    import fmpy

    d = Path(fmpy.__file__).parent / "c-code"
    if not (d / "fmi2Functions.h").exists():
        raise BuildError(f"fmpy's FMI 2 headers were not found in {d}")
    return d


def _fmt(x: float) -> str:
    """A double literal that reads back exactly, for both C and XML."""
    if math.isinf(x):
        return "HUGE_VAL" if x > 0 else "-HUGE_VAL"
    return repr(float(x))


# ---- generated files -----------------------------------------------------------------

def _variables_h(guid: str) -> str:
    vrs = V.value_references()
    lines = [
        "/* variables.h: written by fmu/build.py from fmu/variables.py; do not edit. */",
        "#ifndef QUADROTOR_VARIABLES_H",
        "#define QUADROTOR_VARIABLES_H",
        f'#define QC_GUID "{guid}"',
        f"#define NR {len(V.REALS)}",
        f"#define NB {len(V.BOOLEANS)}",
        f"#define NX {len(V.STATES)}",
        f"#define NZ {V.N_EVENT_INDICATORS}",
        f"#define QC_MAX_STEPS_PER_DOSTEP {V.MAX_SOLVER_STEPS_PER_DOSTEP}LL",
        "enum {",
    ]
    lines += [f"    VR_{V.c_ident(v.name)} = {vrs[v.name]}," for v in V.REALS]
    lines += ["};", "enum {"]
    lines += [f"    VB_{V.c_ident(v.name)} = {vrs[v.name]}," for v in V.BOOLEANS]
    lines += ["};", "#endif", ""]
    return "\n".join(lines)


def _variables_c() -> str:
    caus = {"parameter": "QC_PARAMETER", "input": "QC_INPUT", "output": "QC_OUTPUT",
            "local": "QC_LOCAL"}
    der_of = {v.derivative_of: v.name for v in V.REALS if v.derivative_of}
    lines = [
        "/* variables.c: written by fmu/build.py from fmu/variables.py; do not edit. */",
        "#include <math.h>",
        '#include "config.h"',
        "const VarInfo QC_REAL_INFO[NR] = {",
    ]
    for v in V.REALS:
        start = "NAN" if v.start is None else _fmt(v.start)
        lo = _fmt(-math.inf if v.min is None else v.min)
        hi = _fmt(math.inf if v.max is None else v.max)
        lines.append(f'    {{"{v.name}", {caus[v.causality]}, {start}, {lo}, {hi}}},')
    lines += ["};", "const char *const QC_BOOLEAN_NAMES[NB] = {"]
    lines += [f'    "{v.name}",' for v in V.BOOLEANS]
    lines += ["};", "const fmi2ValueReference QC_STATE_VR[NX] = {"]
    lines += [f"    VR_{V.c_ident(s)}," for s in V.STATES]
    lines += ["};", "const fmi2ValueReference QC_DERIVATIVE_VR[NX] = {"]
    lines += [f"    VR_{V.c_ident(der_of[s])}," for s in V.STATES]
    lines += ["};", ""]
    return "\n".join(lines)


def quoteattr(text: str) -> str:
    """``text`` as a quoted XML attribute value, as ``xml.sax.saxutils.quoteattr`` writes
    it: ``&``, ``<``, ``>``, newline, carriage return and tab escaped, in double quotes
    unless the text holds a double and no single quote. The FMU's hash includes the
    model description, made for every run that checks the cached FMU: importing
    xml.sax.saxutils (it imports urllib.request: http, email, ssl) cost each such run 13
    to 18 ms."""
    for char, entity in (("&", "&amp;"), (">", "&gt;"), ("<", "&lt;"), ("\n", "&#10;"),
                         ("\r", "&#13;"), ("\t", "&#9;")):
        text = text.replace(char, entity)
    if '"' not in text:
        return f'"{text}"'
    if "'" not in text:
        return f"'{text}'"
    return '"' + text.replace('"', "&quot;") + '"'


def model_description(guid: str) -> str:
    """The ``modelDescription.xml`` for the given GUID."""
    reals, bools = V.REALS, V.BOOLEANS
    index = {v.name: i + 1 for i, v in enumerate(reals)}  # 1-based, in XML order
    index.update({v.name: len(reals) + i + 1 for i, v in enumerate(bools)})
    vrs = V.value_references()
    sources = "\n".join(f'      <File name="{s}"/>' for s in SOURCES + ("variables.c",))
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<fmiModelDescription fmiVersion="2.0" modelName="Quadrotor"',
        f'  guid="{guid}"',
        '  description="Four-rotor mini-rotorcraft of Castillo, Dzul and Lozano: rigid body '
        'with four lagged motors, eqs. (1)-(14)"',
        '  generationTool="quadcosim" variableNamingConvention="flat"',
        f'  numberOfEventIndicators="{V.N_EVENT_INDICATORS}">',
        f'  <ModelExchange modelIdentifier="{MODEL_IDENTIFIER}" canGetAndSetFMUstate="true"'
        ' canSerializeFMUstate="true" completedIntegratorStepNotNeeded="false">',
        "    <SourceFiles>", sources, "    </SourceFiles>",
        "  </ModelExchange>",
        f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" '
        'canHandleVariableCommunicationStepSize="true" canGetAndSetFMUstate="true" '
        'canSerializeFMUstate="true">',
        "    <SourceFiles>", sources, "    </SourceFiles>",
        "  </CoSimulation>",
        "  <UnitDefinitions>",
    ]
    for name, base in V.UNITS.items():
        attrs = " ".join(f'{k}="{e}"' for k, e in base.items())
        out.append(f'    <Unit name="{name}"><BaseUnit {attrs}/></Unit>')
    out += [
        "  </UnitDefinitions>",
        "  <LogCategories>",
        '    <Category name="logEvents" description="Touch-down, lift-off and other events"/>',
        '    <Category name="logStatusWarning" description="Warnings"/>',
        '    <Category name="logStatusError" description="Errors"/>',
        "  </LogCategories>",
        f'  <DefaultExperiment startTime="0.0" stopTime="10.0" stepSize="{repr(V.T_PAPER)}"/>',
        "  <ModelVariables>",
    ]
    for i, v in enumerate(reals):
        attrs = [f"name={quoteattr(v.name)}", f'valueReference="{vrs[v.name]}"',
                 f"description={quoteattr(v.description)}", f'causality="{v.causality}"',
                 f'variability="{v.variability}"']
        if v.causality == "parameter":
            attrs.append('initial="exact"')
        real = [f'unit="{v.unit}"']
        if v.start is not None:
            real.append(f'start="{repr(float(v.start))}"')
        if v.min is not None:
            real.append(f'min="{repr(float(v.min))}"')
        if v.max is not None:
            real.append(f'max="{repr(float(v.max))}"')
        if v.derivative_of:
            real.append(f'derivative="{index[v.derivative_of]}"')
        out.append(f'    <!-- {i + 1} --><ScalarVariable {" ".join(attrs)}>'
                   f'<Real {" ".join(real)}/></ScalarVariable>')
    for j, v in enumerate(bools):
        out.append(f'    <!-- {len(reals) + j + 1} --><ScalarVariable name="{v.name}" '
                   f'valueReference="{vrs[v.name]}" description={quoteattr(v.description)} '
                   f'causality="{v.causality}" variability="{v.variability}">'
                   "<Boolean/></ScalarVariable>")
    out += ["  </ModelVariables>", "  <ModelStructure>", "    <Outputs>"]
    outputs = [v for v in reals + bools if v.causality == "output"]
    out += [f'      <Unknown index="{index[v.name]}"/>' for v in outputs]
    out += ["    </Outputs>", "    <Derivatives>"]
    der_of = {v.derivative_of: v.name for v in reals if v.derivative_of}
    out += [f'      <Unknown index="{index[der_of[s]]}"/>' for s in V.STATES]
    out += ["    </Derivatives>", "    <InitialUnknowns>"]
    initial = {index[v.name] for v in outputs} | {index[der_of[s]] for s in V.STATES}
    out += [f'      <Unknown index="{k}"/>' for k in sorted(initial)]
    out += ["    </InitialUnknowns>", "  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(out)


# ---- building ------------------------------------------------------------------------

def _compiler() -> list[str]:
    cc = shlex.split(os.environ.get("CC", "cc"))
    if not shutil.which(cc[0]):
        raise BuildError(f"no C compiler: '{cc[0]}' is not on PATH (set CC, or install gcc)")
    return cc


def source_hash() -> str:
    """Hash of everything the FMU is made of (sources, variable table, flags)."""
    h = hashlib.sha256()
    for name in SOURCES + HEADERS:
        h.update(name.encode() + b"\0" + (C_DIR / name).read_bytes() + b"\0")
    h.update(_variables_h("").encode() + _variables_c().encode())
    h.update(model_description("").encode())
    h.update(" ".join(CFLAGS).encode())
    return h.hexdigest()


def guid_for(digest: str) -> str:
    d = digest[:32]
    return "{" + f"{d[:8]}-{d[8:12]}-{d[12:16]}-{d[16:20]}-{d[20:32]}" + "}"


def write_sources(folder: Path, guid: str) -> None:
    """Write the FMU's C sources (with the generated files and FMI headers) to folder."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in SOURCES + HEADERS:
        shutil.copyfile(C_DIR / name, folder / name)
    (folder / "variables.h").write_text(_variables_h(guid))
    (folder / "variables.c").write_text(_variables_c())
    hdr = _fmi_header_dir()
    for name in FMI_HEADERS:
        shutil.copyfile(hdr / name, folder / name)


def _run_compiler(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"compiling {what} failed:\n" + " ".join(cmd) + "\n" + proc.stderr)


def _compile(src: Path, out: Path) -> None:
    _run_compiler([*_compiler(), *CFLAGS, f"-I{src}", "-o", str(out),
                   *(str(src / s) for s in SOURCES + ("variables.c",)), "-lm"], "the FMU")


def _pack(stage: Path, fmu: Path) -> None:
    with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as z:
        for path in sorted(stage.rglob("*")):
            if path.is_file():
                z.write(path, path.relative_to(stage).as_posix())


def _build_into(tmp: Path, part: Path, guid: str, binary: bool) -> None:
    """Build the FMU into ``part``, staging its files in the private folder ``tmp``."""
    stage = tmp / "fmu"
    write_sources(stage / "sources", guid)
    (stage / "modelDescription.xml").write_text(model_description(guid))
    if binary:
        plat, ext = _platform()
        (stage / "binaries" / plat).mkdir(parents=True)
        _compile(stage / "sources", stage / "binaries" / plat / f"{MODEL_IDENTIFIER}{ext}")
    _pack(stage, part)


def _cached(cached: Path, make, force: bool = False) -> Path:
    """``cached``, made unless it exists (or ``force``): ``make(tmp, part)`` writes it as
    ``part`` in a private folder ``tmp`` beside it, which is then renamed into place,
    under the cache's build lock and after a second look once the lock is held (another
    process may have made it meanwhile)."""
    if force or not cached.exists():
        cached.parent.mkdir(parents=True, exist_ok=True)
        with _build_lock(cached.parent):
            if force or not cached.exists():
                with tempfile.TemporaryDirectory(dir=cached.parent, prefix=".build-") as tmp:
                    part = Path(tmp) / f"part-{cached.name}"
                    make(Path(tmp), part)
                    os.replace(part, cached)
    return cached


@contextmanager
def _build_lock(folder: Path):
    """One build at a time in a cache folder: processes that start together (test workers,
    a sweep's pool on a fresh machine) wait for the first, then find its FMU. Without
    ``fcntl`` (Windows) they build side by side, each renaming its file into place."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(folder / "build.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def build_fmu(out: str | os.PathLike | None = None, *, binary: bool = True,
              force: bool = False) -> Path:
    """Return the path of a built ``Quadrotor.fmu``, building it if needed.

    Parameters
    ----------
    out : path, optional
        Where to write the ``.fmu``. Without it the FMU is kept in :func:`cache_dir`,
        named by its source hash, and reused while the sources are unchanged.
    binary : bool
        ``False`` writes a source-only FMU (``sources/`` and the XML, no binary), for
        other platforms to compile (``fmpy compile``).
    force : bool
        Rebuild even if the cache holds a current FMU.
    """
    digest = source_hash()
    guid = guid_for(digest)
    suffix = "" if binary else "-sources"
    cached = _cached(cache_dir() / f"{MODEL_IDENTIFIER}-{digest[:16]}{suffix}.fmu",
                     lambda tmp, part: _build_into(tmp, part, guid, binary), force)
    if out is None:
        return cached
    out = Path(out)
    if out.is_dir():
        out = out / f"{MODEL_IDENTIFIER}.fmu"
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(cached, out)
    return out


#: The master's one-call exchange (fmu/c/exchange.c): not part of the FMU.
EXCHANGE_SOURCE = "exchange.c"
EXCHANGE_CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-Wall",
                   "-Wextra")


def build_exchange() -> Path:
    """Return the path of the master's exchange library (fmu/c/exchange.c, see
    :meth:`quadcosim.fmu.plant.Plant.exchanger`), building it on first use into
    :func:`cache_dir`, named by a hash of its source, the FMI headers and the flags, as
    :func:`build_fmu` keeps the FMU. Raises BuildError where it cannot be built."""
    _, ext = _platform()
    hdr = _fmi_header_dir()
    h = hashlib.sha256((C_DIR / EXCHANGE_SOURCE).read_bytes())
    for name in FMI_HEADERS:
        h.update(b"\0" + (hdr / name).read_bytes())
    h.update(" ".join(EXCHANGE_CFLAGS).encode())
    return _cached(cache_dir() / f"exchange-{h.hexdigest()[:16]}{ext}",
                   lambda tmp, part: _run_compiler(
                       [*_compiler(), *EXCHANGE_CFLAGS, f"-I{hdr}", "-o", str(part),
                        str(C_DIR / EXCHANGE_SOURCE)], "the exchange"))
