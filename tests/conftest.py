"""Shared fixtures: the FMU is built once per test session (into a private cache)."""

from __future__ import annotations

import math
import os
from contextlib import contextmanager

# pymavlink picks MAVLink 1 or 2 once, at its first import: the ground stations of the
# tests (and the tlog reader) speak MAVLink 2, as the vehicle does.
os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402

# Tests build into their own cache folder unless the caller chose one.
os.environ.setdefault("QUADCOSIM_CACHE_DIR",
                      os.path.join(os.path.dirname(__file__), "..", "build", "test-cache"))

from quadcosim.fmu import build_fmu  # noqa: E402
from quadcosim.fmu.variables import REALS  # noqa: E402

DEFAULTS = {v.name: v.start for v in REALS if v.causality == "parameter"}


def hover_speed(params: dict | None = None) -> float:
    """Motor speed at which the four thrusts carry the weight: w = sqrt(m g / (4 k)), (5)."""
    p = {**DEFAULTS, **(params or {})}
    return math.sqrt(p["m"] * p["g"] / (4.0 * p["k"]))


#: The longest modules, started first so that the two workers of ``-n 2`` (pyproject's
#: addopts; ``--dist loadscope``: a module's tests run in one worker, in file order, and
#: share its fixtures) end together; the one that runs alone as a whole comes first, while
#: the other worker has no long test to finish. The others follow in their usual order.
LONGEST_FIRST = ("test_mavproxy", "test_mavlink_robustness", "test_sweep", "test_mavlink_flood",
                 "test_valgrind", "test_mavsdk", "test_recorder", "test_mavlink",
                 "test_hostile_input", "test_mavlink_flight", "test_analysis", "test_build")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "alone: the test runs while no other test does (its checks are timings "
                   "that another test's load on the cores would spoil: floods, deadlines)")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__, len(rank)))


#: Modules that run alone as a whole, from their module fixtures' set-up to their tear-down:
#: the MAVProxy session (its module fixture) flies in real time and waits on MAVProxy's
#: console with wall-clock timeouts of a few seconds.
ALONE_WHOLE = ("test_mavproxy",)
#: Modules that hold the shared run lock as a whole: their module fixture is a vehicle
#: served in real time from the module's first test to its last, loading the cores between
#: tests as during them, so that an ``alone`` test of the other worker waits for the
#: module's end.
SHARED_WHOLE = ("test_mavlink", "test_mavsdk")


#: Whether this process holds the run lock now (a fixture set up inside a span that holds
#: it does not take it again: flock would make it wait for its own process)
_held: list[bool] = []


@contextmanager
def _run_lock(folder, exclusive: bool):
    """The workers' run lock: exclusive for an ``alone`` test, shared for any other. A
    turnstile taken first keeps the shared takers from starving an exclusive one (flock
    favours neither)."""
    import fcntl

    if _held:
        yield
        return
    with open(folder / "turnstile.lock", "a") as gate, open(folder / "run.lock", "a") as run:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(run, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        fcntl.flock(gate, fcntl.LOCK_UN)
        _held.append(exclusive)
        try:
            yield
        finally:
            _held.pop()
            fcntl.flock(run, fcntl.LOCK_UN)


@pytest.hookimpl(hookwrapper=True)
def pytest_fixture_setup(fixturedef, request):
    """A module's or the session's fixture is set up under the shared run lock, as a test
    runs: setting up a flight, a sweep or a served vehicle loads the cores as a test does,
    and an ``alone`` test of the other worker must not run meanwhile. (The lock of a
    module that runs alone as a whole takes its own.)"""
    factory = getattr(request.config, "_tmp_path_factory", None)  # what tmp_path_factory is
    folder = _workers_folder(factory) if factory is not None else None
    if folder is None or fixturedef.scope == "function" or \
            fixturedef.argname == "_alone_whole_module":
        yield
        return
    with _run_lock(folder, exclusive=False):
        yield


def _workers_folder(tmp_path_factory):
    """The folder common to the workers (None without workers)."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return None
    return tmp_path_factory.getbasetemp().parent


@pytest.fixture(scope="module", autouse=True)
def _alone_whole_module(request, tmp_path_factory):
    folder = _workers_folder(tmp_path_factory)
    name = request.module.__name__
    if folder is None or name not in ALONE_WHOLE + SHARED_WHOLE:
        yield False
        return
    with _run_lock(folder, exclusive=name in ALONE_WHOLE):
        yield name in ALONE_WHOLE


@pytest.fixture(autouse=True)
def _alone_when_marked(request, tmp_path_factory, _alone_whole_module):
    """With several workers, a test marked ``alone`` waits for the other worker's current
    test to end, and the other worker waits for it."""
    folder = _workers_folder(tmp_path_factory)
    if folder is None or _alone_whole_module:  # held already: taking it again would deadlock
        yield
        return
    with _run_lock(folder, request.node.get_closest_marker("alone") is not None):
        yield


@pytest.fixture(scope="session")
def fmu_path():
    return build_fmu()


@pytest.fixture(scope="session")
def controller_fmu(tmp_path_factory):
    """The built-in controller packaged as an FMU (built once per session)."""
    from quadcosim.cosim.controller_fmu import build_controller_fmu

    return build_controller_fmu(tmp_path_factory.mktemp("controller-fmu") / "Controller.fmu")


@pytest.fixture(scope="session")
def pd_fmu(tmp_path_factory):
    """A plain PD hover controller that the project did not make (pythonfmu)."""
    from fmus import build_pd_fmu

    return build_pd_fmu(tmp_path_factory.mktemp("pd-fmu"))
