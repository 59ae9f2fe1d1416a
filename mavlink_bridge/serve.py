"""``quadcosim serve``: a scenario's vehicle, live on MAVLink, in real time."""

from __future__ import annotations

import gc
import signal
import sys
import threading
import time
from pathlib import Path

from quadcosim.cosim.master import Master
from quadcosim.cosim.run import COLUMNS, VEHICLE_COLUMNS, Recorder
from quadcosim.cosim.scenario import Scenario

from .bridge import DEFAULT_HOME, MavlinkBridge

DEFAULT_URLS = ["udpout:127.0.0.1:14550"]


def parse_home(text: str | None) -> tuple[float, float, float]:
    if not text:
        return DEFAULT_HOME
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"--home {text!r}: expected LAT,LON,ALT (degrees, degrees, metres)")
    lat, lon, alt = (float(p) for p in parts)
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -500 <= alt <= 9000):
        raise ValueError(f"--home {text!r}: latitude, longitude or altitude out of range")
    return lat, lon, alt


def serve_scenario(scenario: Scenario, urls: list[str], *, home=DEFAULT_HOME,
                   autopilot: str = "px4", out_dir: str | Path = "results",
                   realtime: float = 1.0, signing_key: bytes | None = None,
                   stop_after: float | None = None, on_ready=None):
    """Run until SIGINT/SIGTERM (or ``stop_after`` wall-clock seconds): the vehicle
    starts on the ground, disarmed, at the scenario's initial x, y (a scenario that
    commands its vehicle, such as a mission, keeps its script: it flies as
    ``quadcosim run`` flies it). Returns the RunResult and the bridge; results.csv and the
    .tlog are in out_dir."""
    i = scenario.initial
    flown = scenario.has_vehicle  # its script commands the vehicle: they run live too
    scenario = scenario.model_copy(update={
        "initial": i.model_copy(update={"z": 0.0, "theta": 0.0, "phi": 0.0}),
        "script": scenario.script if flown else []})
    units, conns = scenario.build(vehicle=True)
    out = Path(out_dir)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    bridge = MavlinkBridge(urls, home=home, autopilot=autopilot,
                           tlog=out / f"{scenario.name}-{stamp}.tlog", signing_key=signing_key)
    recorder = Recorder(out / "results.csv", {**COLUMNS, **VEHICLE_COLUMNS}, flush_every=14,
                        keep=False)
    master = Master(units, conns, step=scenario.simulation.T, observers=[recorder, bridge],
                    realtime=realtime)
    stop_requests = []

    def request_stop(signum, _frame):
        stop_requests.append(signum)
        master.request_stop(f"stopped by signal {signal.Signals(signum).name}")

    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            old[sig] = signal.signal(sig, request_stop)
    timer = None
    if stop_after is not None:
        timer = threading.Timer(stop_after, master.request_stop, args=("time limit",))
        timer.daemon = True
        timer.start()
    # A real-time loop beside a receiver thread: hand the interpreter over often (1 ms
    # rather than 5 ms), and keep the long-lived start-up objects out of the collector's
    # full passes, whose pauses would otherwise stall communication points.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.001)
    gc.collect()
    gc.freeze()
    try:
        if on_ready is not None:
            on_ready(master, bridge)
        result = master.run(None, script=scenario.script_runner(scenario.simulation.T))
    finally:
        gc.unfreeze()
        sys.setswitchinterval(switch)
        if timer is not None:
            timer.cancel()
        for sig, h in old.items():
            signal.signal(sig, h)
    return result, bridge
