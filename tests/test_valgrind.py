"""The FMU's binary under bad input, and under valgrind.

``tests/c/harness.c`` loads ``binaries/linux64/Quadrotor.so`` with ``dlopen`` and runs
instantiate / initialize / step / get-set-serialize state / bad calls / reset / free
cycles (Model Exchange every 10th cycle). Every bad call (NaN and Inf inputs, parameters
out of range or set after initialization, outputs set, unknown value references, calls in
the wrong state, bad step sizes and communication points, a wrong GUID, NULL arrays,
garbage state bytes, Model Exchange calls on a Co-Simulation instance, ...) must return
fmi2Error with a log message naming the variable, and fmi2Reset must bring the instance
back. The harness is compiled against the FMU's own ``sources/`` folder, so the value
references and the GUID come from the generated ``variables.h``.

Acceptance: every bad input gives an error, not a crash; 1000 cycles under valgrind report
no leaks and no invalid accesses. The valgrind test is skipped only where valgrind is not
installed (the CI script installs it).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

HARNESS_C = Path(__file__).parent / "c" / "harness.c"
PLATFORM = "linux64"

#: The harness's only stdout line on success; anything else on stdout came from the FMU.
SUMMARY = re.compile(
    r"harness: OK: (?P<cycles>\d+) cycles, \d+ good calls, (?P<bad>\d+) bad calls rejected, "
    r"0 checks failed, \d+ FMU allocations\n")

VALGRIND_CYCLES = 1000

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux") or sys.maxsize <= 2**32,
    reason="the dlopen harness drives the linux64 binary")


def _run(cmd: list[str], timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _report(proc: subprocess.CompletedProcess, tail: int = 6000) -> str:
    return (f"exit status {proc.returncode}\n--- stdout ---\n{proc.stdout[-tail:]}"
            f"\n--- stderr ---\n{proc.stderr[-tail:]}")


@pytest.fixture(scope="module")
def harness(fmu_path, tmp_path_factory) -> tuple[Path, Path, Path]:
    """(harness executable, the FMU's shared library, the unzipped FMU folder)."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (gcc) to build tests/c/harness.c")
    tmp = tmp_path_factory.mktemp("valgrind")
    unzipped = tmp / "fmu"
    with zipfile.ZipFile(fmu_path) as z:
        z.extractall(unzipped)
    lib = unzipped / "binaries" / PLATFORM / "Quadrotor.so"
    assert lib.is_file(), f"{fmu_path} has no {lib.relative_to(unzipped)}"
    exe = tmp / "harness"
    cmd = [cc, "-std=c99", "-g", "-O1", "-Wall", f"-I{unzipped / 'sources'}", "-o", str(exe),
           str(HARNESS_C), "-ldl", "-lm"]
    proc = _run(cmd, timeout=120)
    assert proc.returncode == 0, "compiling the harness failed:\n" + " ".join(cmd) + \
        "\n" + proc.stderr
    assert "warning" not in proc.stderr, proc.stderr
    return exe, lib, unzipped


def test_harness_guid_is_the_model_description_guid(harness):
    """The harness instantiates with variables.h's QC_GUID: it must be the XML's."""
    _, _, unzipped = harness
    header = (unzipped / "sources" / "variables.h").read_text()
    xml = (unzipped / "modelDescription.xml").read_text()
    guid_h = re.search(r'#define QC_GUID "([^"]+)"', header)
    guid_xml = re.search(r'\bguid="([^"]+)"', xml)
    assert guid_h and guid_xml
    assert guid_h.group(1) == guid_xml.group(1)


def test_bad_calls_are_errors_not_crashes(harness):
    """A short run without valgrind: every check passes, the FMU writes nothing itself."""
    exe, lib, _ = harness
    proc = _run([str(exe), str(lib), "50"], timeout=120)
    assert proc.returncode == 0, _report(proc)
    # stdout holds the harness's summary line and nothing else: the FMU prints nothing
    m = SUMMARY.fullmatch(proc.stdout)
    assert m, "unexpected stdout (the FMU must not print):\n" + _report(proc)
    assert int(m["cycles"]) == 50
    assert int(m["bad"]) > 50 * 50  # dozens of bad calls per cycle
    # the harness writes to stderr only when a check fails; the FMU writes nothing there
    assert proc.stderr == "", _report(proc)


def test_harness_detects_a_wrong_library(harness, tmp_path):
    """The harness fails loudly (exit 2), it does not pass vacuously, on a bad library."""
    exe, _, _ = harness
    bogus = tmp_path / "not-an-fmu.so"
    bogus.write_bytes(b"\x7fELF garbage")
    proc = _run([str(exe), str(bogus), "1"], timeout=60)
    assert proc.returncode == 2, _report(proc)
    assert proc.stdout == ""


_LEAK_KINDS = ("definitely lost", "indirectly lost", "possibly lost")


@pytest.mark.skipif(shutil.which("valgrind") is None,
                    reason="valgrind is not installed (the CI script installs it): the "
                           "memory check of the FMU did not run")
def test_valgrind_1000_cycles_no_leaks_no_invalid_access(harness):
    exe, lib, _ = harness
    cmd = ["valgrind", "--leak-check=full", "--errors-for-leak-kinds=definite,indirect,possible",
           "--error-exitcode=99", str(exe), str(lib), str(VALGRIND_CYCLES)]
    start = time.monotonic()
    proc = _run(cmd, timeout=900)
    elapsed = time.monotonic() - start
    report = _report(proc) + f"\n(valgrind run took {elapsed:.0f} s)"
    # 99: valgrind found errors (invalid accesses, uninitialised values, leaks);
    # 1: a harness check failed; anything else: a crash
    assert proc.returncode == 0, report
    m = SUMMARY.fullmatch(proc.stdout)
    assert m and int(m["cycles"]) == VALGRIND_CYCLES, report
    err = proc.stderr
    assert re.search(r"ERROR SUMMARY: 0 errors from 0 contexts", err), report
    if "All heap blocks were freed -- no leaks are possible" not in err:
        for kind in _LEAK_KINDS:
            found = re.search(rf"{kind}: ([\d,]+) bytes in ([\d,]+) blocks", err)
            assert found and found.group(1) == "0", f"{kind}:\n{report}"
    assert "Invalid read" not in err and "Invalid write" not in err, report
    assert "uninitialised" not in err, report
