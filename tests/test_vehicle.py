"""The vehicle (commander and navigator) at full simulation speed, with no socket:
through scenario files and through its Python API (``VehicleUnit.submit``). Missions,
every flight mode, every failsafe, every command's refusal, and the one-point rule (a
command changes the controller's inputs at the communication point it is applied at).

The expectations come from the recorded run (the plant's own trajectory in
results.csv's columns) and from the documented numbers (parameters, step T), not from
the vehicle's own bookkeeping.
"""

from __future__ import annotations

import ast
import math
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import pytest

from quadcosim.cosim.master import Master
from quadcosim.cosim.run import COLUMNS, Recorder, run_scenario
from quadcosim.cosim.scenario import Expect, ScenarioError, load, loads
from quadcosim.cosim.vehicle import Fence, FenceZone, FlightMode, ItemKind, LandedState, MissionItem
from quadcosim.cosim.verify import evaluate

ROOT = Path(__file__).resolve().parents[1]
T = 1 / 14
#: what the tests record besides the usual columns
EXTRA = {"armed": "controller.armed", "mode_yaw": "controller.mode_yaw",
         "mode_throttle": "controller.mode_throttle", "manual_yaw": "controller.manual_yaw",
         "vx_ref": "controller.vx_ref", "flight_mode": "vehicle.flight_mode",
         "landed": "vehicle.landed_state"}
MODES = list(FlightMode)
UP = """
[[script]]
time = 0.5
command = "arm"

[[script]]
time = 1.0
command = "takeoff"
altitude = 0.5
"""


class Flight:
    """A vehicle scenario (TOML text) run through the master, with Python API calls at
    chosen times: ``at(t, command, **args)`` or ``call(t, fn)`` (fn(vehicle))."""

    def __init__(self, text: str, fmu, overrides=(), stop_time: float = 20.0):
        self.scenario = loads(text, "<test>", list(overrides), stop_time=stop_time)
        units, conns = self.scenario.build(fmu=fmu)
        self.units = {u.name: u for u in units}
        self.vehicle = self.units["vehicle"]
        self.controller = self.units["controller"]
        self.recorder = Recorder(None, columns={**COLUMNS, **EXTRA})
        self.master = Master(units, conns, step=Fraction(1, 14), observers=[self.recorder])
        self._at: dict[int, list] = {}
        self.pending = []

    def at(self, t: float, command: str, **args) -> None:
        self.call(t, lambda v: self.pending.append(v.submit(command, **args)))

    def call(self, t: float, fn) -> None:
        self._at.setdefault(round(t / T), []).append(fn)

    def run(self) -> Flight:
        scripted = self.scenario.script_runner(self.scenario.simulation.T)

        def script(master, k):
            if scripted is not None:
                scripted(master, k)
            for fn in self._at.get(k, ()):
                fn(self.vehicle)

        self.result = self.master.run(self.scenario.simulation.n_steps, script=script)
        assert self.result.status == "completed", self.result.reason
        self.d = self.recorder.data
        return self

    # what the record says
    def k_of(self, t: float) -> int:
        return round(t / T)

    def pos(self, k: int) -> tuple[float, float, float]:
        d = self.d
        return d["x"][k], d["y"][k], d["z"][k]

    def texts(self) -> list[str]:
        return [e["text"] for e in self.vehicle.texts]

    def text_time(self, fragment: str) -> float:
        return next(e["t"] for e in self.vehicle.texts if fragment in e["text"])

    def mode_at(self, k: int) -> FlightMode:
        return MODES[int(self.d["flight_mode"][k])]


def fly(text, fmu, *calls, overrides=(), stop_time=20.0) -> Flight:
    f = Flight(text, fmu, overrides, stop_time)
    for t, command, args in calls:
        f.at(t, command, **args)
    return f.run()


# ---- the unit in the graph ------------------------------------------------------------

def test_the_vehicle_module_has_no_pymavlink():
    for name in ("vehicle.py", "params.py"):
        tree = ast.parse((ROOT / "cosim" / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module or ""]
                assert not any(m.split(".")[0] == "pymavlink" for m in mods), name
    # nor does flying a mission load it
    code = ("import sys; from quadcosim.cosim.scenario import load; "
            "from quadcosim.cosim.run import run_scenario; "
            f"run_scenario(load({str(ROOT / 'scenarios' / 'mission.toml')!r}, stop_time=2), "
            "progress=False, figures=False); print('pymavlink' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip() == "False", out.stderr


def test_only_the_vehicle_drives_the_reference_and_the_switches(fmu_path):
    f = Flight(UP, fmu_path)
    driven = {c.dst: c.src for c in f.master.connections}
    for name in ("x_ref", "y_ref", "z_ref", "psi_ref", "vx_ref", "vy_ref", "vz_ref", "armed",
                 "mode_throttle", "mode_yaw", "mode_pitch", "mode_roll", "manual_throttle",
                 "manual_yaw", "manual_pitch", "manual_roll"):
        assert driven[f"controller.{name}"] == f"vehicle.{name}"
    assert "reference" not in f.units  # no second source of setpoints
    # a scenario without a vehicle keeps the reference unit and the controller's own
    # switches
    units, conns = load(ROOT / "scenarios" / "hover.toml").build(fmu=fmu_path)
    assert "vehicle" not in {u.name for u in units}
    assert not any(dst.startswith("controller.mode_") or dst == "controller.armed"
                   for _, dst in conns)


def test_a_command_takes_effect_at_the_point_it_is_applied(fmu_path):
    """Arm at k: the controller samples armed = 1 at k, so the motor commands it hands
    the plant at k + 1 are its first non-zero ones. A go-to at k: the reference is the
    vehicle's position at k, and moves on at the leg's speed from there."""
    f = fly(UP, fmu_path, (6.0, "goto", {"x": 0.5, "y": 0.0, "z": 0.5}), stop_time=8.0)
    d, k = f.d, f.k_of(0.5)
    assert d["armed"][k - 1] == 0.0 and d["armed"][k] == 1.0
    assert d["w1_cmd"][k] == 0.0 and d["w1_cmd"][k + 1] > 0.0
    assert all(d[f"w{i}_cmd"][j] == 0.0 for i in range(1, 5) for j in range(k))
    k = f.k_of(6.0)
    speed = f.vehicle.params.values["QC_MIS_SPEED"]
    assert d["x_ref"][k - 1] == d["x_ref"][k - 2]  # holding before
    assert d["x_ref"][k] == d["x"][k]  # the leg starts here
    vx = speed * (0.5 - d["x"][k]) / math.dist((d["x"][k], d["y"][k], d["z"][k]),
                                                (0.5, 0.0, 0.5))
    assert d["vx_ref"][k + 1] == pytest.approx(vx, rel=1e-9)
    assert d["x_ref"][k + 1] - d["x_ref"][k] == pytest.approx(vx * T, rel=1e-9)


def test_submit_refuses_an_unknown_command_at_once(fmu_path):
    f = Flight(UP, fmu_path)
    with pytest.raises(ValueError, match="unknown vehicle command 'fly'; commands: arm"):
        f.vehicle.submit("fly")


# ---- missions -------------------------------------------------------------------------

def test_mission_scenario_reaches_every_item_in_order_and_lands_at_home(fmu_path):
    s = load(ROOT / "scenarios" / "mission.toml")
    out = run_scenario(s, progress=False, figures=False, fmu=fmu_path)
    checks = evaluate(s, out.summary)
    assert all(c.passed for c in checks), [c for c in checks if not c.passed]
    d, v = out.data, out.summary["vehicle"]
    items = s.mission.items
    assert [r["seq"] for r in v["reached"]] == [0, 1, 2]
    times = [r["t"] for r in v["reached"]]
    assert times == sorted(times)
    k_prev = round(8.0 / T)  # the mission starts at 8 s
    for r, item in zip(v["reached"], items, strict=True):
        radius = item.acceptance_radius or 0.1  # QC_ACC_RAD's default
        # reached at the first point within the item's radius after the previous one was
        # reached, plus its loiter time (rounded up to a point)
        first = next(j for j in range(k_prev + 1, len(d["time"])) if math.dist(
            (d["x"][j], d["y"][j], d["z"][j]), (item.x, item.y, item.z)) <= radius)
        wait = r["t"] - d["time"][first]
        assert item.loiter - 1e-9 <= wait < item.loiter + T, (r, item)
        k_prev = round(r["t"] / T)
    assert times[1] - times[0] >= 2.0  # item 1 loiters 2 s
    # landed at home (where it armed), motors stopped, at the end
    assert d["z"][-1] == 0.0 and d["w1_cmd"][-1] == 0.0
    assert math.hypot(d["x"][-1], d["y"][-1]) < 0.05
    assert [c["command"] for c in v["commands"]] == ["arm", "takeoff", "mission", "rtl"]
    assert all(c["accepted"] for c in v["commands"])


def test_legs_fly_at_the_item_speed(fmu_path):
    """The reference moves along each leg at the item's speed (or the mission's)."""
    s = load(ROOT / "scenarios" / "mission.toml")
    out = run_scenario(s, progress=False, figures=False, fmu=fmu_path)
    d = out.data
    reached = {r["seq"]: round(r["t"] / T) for r in out.summary["vehicle"]["reached"]}
    for seq, speed in ((1, 0.5), (2, 0.3)):  # the mission's 0.5 m/s, item 2's own 0.3
        k = reached[seq - 1] + 3  # on the leg to item seq
        v = math.dist((d["x_ref"][k + 1], d["y_ref"][k + 1], d["z_ref"][k + 1]),
                      (d["x_ref"][k], d["y_ref"][k], d["z_ref"][k])) / T
        assert v == pytest.approx(speed, rel=1e-6)


def _summary(reached, landed="on_ground", armed=False, distance=0.0, items=3):
    return {"status": "completed", "reason": "", "peak": {}, "vehicle": {
        "mission_items": items, "reached": [{"seq": s, "t": t} for s, t in reached],
        "landed": landed, "armed": armed, "distance_from_home": distance}}


@pytest.mark.parametrize("reached,landed,armed,distance,ok", [
    ([(0, 1.0), (1, 2.0), (2, 3.0)], "on_ground", False, 0.01, (True, True, True)),
    ([(1, 1.0), (0, 2.0), (2, 3.0)], "on_ground", False, 0.01, (False, False, True)),
    ([(0, 1.0), (1, 2.0)], "on_ground", False, 0.01, (False, False, True)),
    ([(0, 1.0), (1, 2.0), (2, 3.0), (2, 4.0)], "on_ground", False, 0.01, (False, False, True)),
    ([(0, 1.0), (1, 2.0), (2, 30.0)], "on_ground", False, 0.01, (True, False, True)),
    ([(0, 1.0), (1, 2.0), (2, 3.0)], "in_air", True, 0.01, (True, True, False)),
    ([(0, 1.0), (1, 2.0), (2, 3.0)], "on_ground", True, 0.01, (True, True, False)),
    ([(0, 1.0), (1, 2.0), (2, 3.0)], "on_ground", False, 0.06, (True, True, False)),
])
def test_mission_criteria(reached, landed, armed, distance, ok):
    """In order means 0, 1, ..., n-1 exactly; by 27 s; landed, disarmed and within 5 cm."""
    s = load(ROOT / "scenarios" / "mission.toml")
    s = s.model_copy(update={"expect": Expect(completes=False, mission_reached=True,
                                              mission_within=27.0, home_within=0.05)})
    checks = {c.name: c.passed for c in evaluate(s, _summary(reached, landed, armed,
                                                             distance))}
    assert (checks["mission items reached in order"],
            checks["last mission item reached at [s]"],
            checks["landed and disarmed at home [m]"]) == ok


def test_a_broken_mission_fails_verify_at_the_cli(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "verify",
                           str(ROOT / "scenarios" / "mission.toml"),
                           "--set", "mission.items.1.x=30"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "FAIL  mission  mission items reached in order" in proc.stdout
    assert "FAIL  mission  landed and disarmed at home" in proc.stdout


MISSION = """
[mission]
items = [{ x = 0.4, y = 0.0, z = 0.5 }, { x = 0.4, y = 0.4, z = 0.5 }]
"""


def test_mission_api_takeoff_item_speed_item_land_item_and_yaw(fmu_path):
    f = Flight(UP, fmu_path, stop_time=30.0)
    items = [MissionItem(None, None, 0.7, ItemKind.TAKEOFF, yaw=0.3),
             MissionItem(kind=ItemKind.SPEED, speed=0.6),
             MissionItem(kind=ItemKind.SPEED),  # no change
             MissionItem(0.5, 0.0, 0.7),
             MissionItem(0.5, 0.0, 0.0, ItemKind.LAND)]
    f.at(4.0, "set_mission", items=items)
    f.at(4.0, "mission")
    f.run()
    d, v = f.d, f.vehicle
    assert [s for s, _ in v.reached] == [0, 1, 2, 3, 4]
    k0, k1, k2 = (f.k_of(t) for _, t in v.reached[:3])
    assert k0 == k1 == k2  # a speed item is done as soon as it is applied
    assert d["z"][k0] == pytest.approx(0.7, abs=0.1)
    assert d["psi_ref"][k0 - 1] == 0.3  # the takeoff item's heading
    k = k2 + 3
    assert math.dist((d["x_ref"][k + 1], d["y_ref"][k + 1], d["z_ref"][k + 1]),
                     (d["x_ref"][k], d["y_ref"][k], d["z_ref"][k])) / T == \
        pytest.approx(0.6, rel=1e-6)
    # the land item: it lands there and disarms
    assert not v.armed and v.landed is LandedState.ON_GROUND
    assert d["z"][-1] == 0.0 and math.dist((d["x"][-1], d["y"][-1]), (0.5, 0.0)) < 0.1
    assert "Landing detected, disarmed" in f.texts()


def test_mission_finished_holds_the_last_waypoint_and_set_current_skips(fmu_path):
    f = Flight(UP + MISSION, fmu_path, stop_time=25.0)
    f.at(4.0, "set_current", seq=1)
    f.at(4.0, "mission")
    f.at(5.0, "set_current", seq=5)
    f.run()
    assert [s for s, _ in f.vehicle.reached] == [1]  # item 0 skipped
    assert "Mission finished, holding" in f.texts()
    assert f.mode_at(-1) is FlightMode.HOLD
    assert math.dist(f.pos(-1), (0.4, 0.4, 0.5)) < 0.02
    assert f.pending[2].result.reason == "Mission item 5 does not exist"


def test_clear_mission_in_flight_holds(fmu_path):
    f = Flight(UP + MISSION, fmu_path, stop_time=10.0)
    f.at(4.0, "mission")
    f.at(5.0, "clear_mission")
    f.run()
    k = f.k_of(5.0)
    assert f.mode_at(k) is FlightMode.HOLD and f.vehicle.mission == []
    assert f.d["x_ref"][k] == pytest.approx(f.d["x"][k], abs=1e-12)  # held there


# ---- every flight mode ---------------------------------------------------------------

def test_takeoff_climbs_to_its_altitude_then_holds(fmu_path):
    f = fly(UP, fmu_path, stop_time=10.0)
    t = f.text_time("Takeoff complete")
    k = f.k_of(t)
    assert abs(f.d["z"][k] - 0.5) < 0.05 and abs(f.d["z"][k - 1] - 0.5) >= 0.05
    assert f.mode_at(k) is FlightMode.HOLD and f.mode_at(k - 1) is FlightMode.TAKEOFF
    assert LandedState(f.vehicle.landed) is LandedState.IN_AIR
    assert f.d["z"][-1] == pytest.approx(0.5, abs=0.01)


def test_takeoff_while_disarmed_waits_for_arming(fmu_path):
    text = """
[[script]]
time = 0.5
command = "takeoff"

[[script]]
time = 3.0
command = "arm"
"""
    f = fly(text, fmu_path, stop_time=8.0)
    assert max(f.d["z"][:f.k_of(3.0) + 1]) == 0.0  # nothing before arming
    alt = f.vehicle.params.values["MIS_TAKEOFF_ALT"]  # no altitude: the parameter
    assert f.d["z"][-1] == pytest.approx(alt, abs=0.02)


def test_land_descends_and_disarms_after_a_second_on_the_ground(fmu_path):
    text = UP + """
[[script]]
time = 5.0
command = "land"
"""
    f = fly(text, fmu_path, stop_time=12.0)
    d = f.d
    k_land = f.k_of(5.0)
    assert f.mode_at(k_land) is FlightMode.LAND
    t_dis = f.text_time("Landing detected, disarmed")
    # independent: the first point from which the plant is on the ground (z < 0.01 and
    # |vz| < 0.05) for good; the detector waits 1 s from there
    k_ground = next(k for k in range(k_land, len(d["time"]))
                    if all(d["z"][j] < 0.01 and abs(d["vz"][j]) < 0.05
                           for j in range(k, f.k_of(t_dis) + 1)))
    assert t_dis - d["time"][k_ground] == pytest.approx(1.0, abs=T + 1e-9)
    assert d["armed"][f.k_of(t_dis)] == 0.0 and d["w1_cmd"][-1] == 0.0
    # the reference descends at min(QC_MIS_SPEED, 0.3 m/s) = 0.3 m/s
    k = k_land + 5
    assert (d["z_ref"][k + 1] - d["z_ref"][k]) / T == pytest.approx(-0.3, rel=1e-9)


def test_return_climbs_flies_home_and_lands(fmu_path):
    text = UP + """
[params]
RTL_RETURN_ALT = 0.8

[[script]]
time = 4.0
command = "goto"
x = 0.6
y = 0.4
z = 0.3

[[script]]
time = 12.0
command = "rtl"
"""
    f = fly(text, fmu_path, stop_time=35.0)
    d = f.d
    k = f.k_of(12.0)
    assert f.mode_at(k) is FlightMode.RTL
    # it climbs first: the reference stays above the goto point until near 0.8 m
    k_move = next(j for j in range(k, len(d["time"]))
                  if math.hypot(d["x_ref"][j] - d["x_ref"][k], d["y_ref"][j] - d["y_ref"][k])
                  > 1e-9)
    assert d["z"][k_move] == pytest.approx(0.8, abs=0.05)
    assert max(d["z"][k:]) < 0.9
    assert not f.vehicle.armed and d["z"][-1] == 0.0
    assert math.hypot(d["x"][-1], d["y"][-1]) < 0.05  # home: where it armed


def test_the_horizontal_speed_of_a_leg_is_at_most_MPC_XY_VEL_MAX(fmu_path):
    f = fly(UP + "\n[params]\nQC_MIS_SPEED = 0.5\nMPC_XY_VEL_MAX = 0.2\n", fmu_path,
            (4.0, "goto", {"x": 1.0, "y": 0.0, "z": 1.0}), stop_time=6.0)
    k = f.k_of(4.0) + 3
    d = f.d
    assert math.hypot(d["x_ref"][k + 1] - d["x_ref"][k], d["y_ref"][k + 1] - d["y_ref"][k]) \
        / T == pytest.approx(0.2, rel=1e-6)
    # a vertical leg is not capped: QC_MIS_SPEED
    f = fly(UP + "\n[params]\nQC_MIS_SPEED = 0.5\nMPC_XY_VEL_MAX = 0.2\n", fmu_path,
            (4.0, "goto", {"x": 0.0, "y": 0.0, "z": 1.5}), stop_time=6.0)
    k = f.k_of(4.0) + 3
    assert (f.d["z_ref"][k + 1] - f.d["z_ref"][k]) / T == pytest.approx(0.5, rel=1e-6)


def test_hold_stops_a_leg_where_the_vehicle_is(fmu_path):
    f = fly(UP, fmu_path, (4.0, "goto", {"x": 1.0, "y": 0.0, "z": 0.5}),
            (5.0, "hold", {}), stop_time=12.0)
    k = f.k_of(5.0)
    x_hold = f.d["x"][k]
    assert 0.0 < x_hold < 0.5
    assert f.d["x_ref"][k] == x_hold and f.d["vx_ref"][k] == 0.0
    assert f.d["x"][-1] == pytest.approx(x_hold, abs=0.05)


@pytest.mark.parametrize("mode", ["posctl", "hold", "manual", "stabilized", "altctl"])
def test_holding_modes_hold_where_the_vehicle_is(mode, fmu_path):
    """Entered while flying a leg, each of them holds where the vehicle is then (the
    manual ones too, with no joystick: every axis automatic)."""
    f = fly(UP, fmu_path, (4.0, "goto", {"x": 1.0, "y": 0.0, "z": 0.5}),
            (5.0, "mode", {"mode": mode}), stop_time=16.0)
    k = f.k_of(5.0)
    assert f.mode_at(k) is FlightMode(mode) and f.mode_at(-1) is FlightMode(mode)
    assert set(f.d["x_ref"][k:]) == {f.d["x"][k]}
    assert f.d["x"][-1] == pytest.approx(f.d["x"][k], abs=0.03)
    assert set(f.d["mode_yaw"][k:]) == {0.0}


@pytest.mark.parametrize("mode,z", [("takeoff", 0.8), ("land", 0.0), ("rtl", 0.0),
                                    ("mission", 0.5)])
def test_mode_command_enters_the_auto_modes_as_their_commands_do(mode, z, fmu_path):
    f = Flight(UP + MISSION + "\n[params]\nMIS_TAKEOFF_ALT = 0.8\n", fmu_path,
               stop_time=25.0)
    f.at(4.0, "mode", mode=mode)
    f.run()
    assert f.pending[0].result.accepted
    assert f.mode_at(f.k_of(4.0)) is FlightMode(mode)
    assert f.mode_at(-1) is FlightMode.HOLD  # each ends holding (landed, disarmed)
    assert f.d["z"][-1] == pytest.approx(z, abs=0.02)
    assert f.vehicle.armed == (z > 0)


def test_offboard_setpoints_only_in_offboard_mode(fmu_path):
    f = Flight(UP, fmu_path, stop_time=16.0)
    f.at(4.0, "setpoint", x=0.3, y=0.0, z=0.5)  # in hold: ignored
    f.at(5.0, "mode", mode="offboard")
    f.at(5.0, "setpoint", x=0.3, y=-0.2, z=0.6, psi=0.2)
    f.at(6.0, "setpoint", x=math.nan, y=0.0, z=0.5)
    f.at(6.0, "setpoint", x=0.0, y=0.0, z=500.0)
    f.run()
    ignored, ok, nan, far = (p.result for p in f.pending[:1] + f.pending[2:])
    assert not ignored and "not in offboard mode" in ignored.reason
    assert ok.accepted
    assert nan.reason == "setpoint rejected: not finite"
    assert far.reason == "setpoint rejected: out of range"
    assert f.vehicle.counters["setpoint_not_offboard"] == 1
    assert f.d["x"][f.k_of(4.9)] == pytest.approx(0.0, abs=0.01)
    assert f.pos(-1) == pytest.approx((0.3, -0.2, 0.6), abs=0.02)
    assert f.d["psi"][-1] == pytest.approx(0.2, abs=0.01)


def _stick(f, t0, t1, x=0, y=0, z=500, r=0):
    for k in range(round(t0 / T), round(t1 / T)):
        f.at(k * T, "manual_control", x=x, y=y, z=z, r=r)


def test_joystick_flies_the_selected_axes_in_stabilized(fmu_path):
    text = UP + """
[params]
QC_MAN_THR = 0
QC_MAN_PITCH = 0
QC_MAN_ROLL = 0
"""
    f = Flight(text, fmu_path, stop_time=10.0)
    f.at(4.0, "mode", mode="stabilized")
    _stick(f, 4.0, 6.0, r=1000)  # full right yaw
    f.run()
    d = f.d
    k = f.k_of(5.0)
    tau = f.vehicle.params.values["QC_MAN_TAU_MAX"]
    assert d["mode_yaw"][k] == 1.0 and d["mode_throttle"][k] == 0.0
    assert d["manual_yaw"][k] == -tau and d["tau_psi"][k] == -tau
    assert d["psi"][f.k_of(6.0)] < d["psi"][f.k_of(4.0)] - 0.2  # clockwise
    assert d["z"][f.k_of(6.0)] == pytest.approx(0.5, abs=0.05)  # throttle automatic


def test_arming_in_a_manual_mode_wants_the_throttle_low(fmu_path):
    text = """
[[script]]
time = 0.5
command = "mode"
mode = "manual"
"""
    f = Flight(text, fmu_path, stop_time=3.0)
    f.at(1.0, "manual_control", x=0, y=0, z=800, r=0)
    f.at(1.0, "arm")
    f.at(2.0, "manual_control", x=0, y=0, z=0, r=0)
    f.at(2.0, "arm")
    f.run()
    assert f.pending[1].result.reason == "Arming denied: throttle not low"
    assert f.pending[3].result.accepted and f.vehicle.armed


@pytest.mark.parametrize("delay", [1.0, 0.0])
def test_a_manual_landing_is_detected_and_disarms_as_a_descent_does(fmu_path, delay):
    """Flown down with the stick in manual mode: on the ground COM_DISARM_LAND seconds
    (PX4's land detector, in every mode), then landed and disarmed, the mode kept; with
    COM_DISARM_LAND 0, landed after LAND_DETECT_S and armed still."""
    from quadcosim.cosim.vehicle import GROUND_Z, LAND_DETECT_S

    text = UP + f"""
[[script]]
time = 5.0
command = "mode"
mode = "manual"

[params]
COM_DISARM_LAND = {delay}
"""
    f = Flight(text, fmu_path, stop_time=16.0)
    _stick(f, 5.0, 16.0, z=300)  # below hover thrust: down
    f.run()
    d = f.d
    flew = next(k for k, z in enumerate(d["z"]) if z > 0.3)
    down = next(k for k in range(flew, len(d["z"])) if d["z"][k] < GROUND_Z)
    armed_until = max(k for k, a in enumerate(d["armed"]) if a)
    assert f.vehicle.mode is FlightMode.MANUAL
    if delay > 0:
        assert not f.vehicle.armed and "Landing detected, disarmed" in f.texts()
        assert (armed_until - down) * T >= delay - 2 * T
        assert (armed_until - down) * T <= delay + 0.5
    else:
        assert f.vehicle.armed and "Landing detected" in f.texts()
        assert f.text_time("Landing detected") - down * T >= LAND_DETECT_S - 2 * T
    assert f.vehicle.landed is LandedState.ON_GROUND


@pytest.mark.parametrize(("left", "minimum", "reason"), [
    (0.10, 0.0, None),  # low (below BAT_LOW_THR 0.15) only: PX4 warns and arms
    (0.06, 0.0, "Arming denied: battery critical (6 %)"),  # below BAT_CRIT_THR 0.07
    (0.04, 0.0, "Arming denied: battery emergency (4 %)"),  # below BAT_EMERGEN_THR 0.05
    (0.40, 0.5, "Arming denied: battery 40 %, below COM_ARM_BAT_MIN (50 %)"),
    (0.60, 0.5, None),
])
def test_arming_wants_the_battery_as_px4s_battery_check_does(fmu_path, left, minimum,
                                                             reason):
    """PX4's batteryCheck: disarmed at or below the critical level, arming is refused;
    at the low level it is a warning only; COM_ARM_BAT_MIN, if set, is a floor of its
    own. SYS_STATUS's pre-arm bit says so before the attempt."""
    from quadcosim.mavlink_bridge import streams

    f = Flight('[[script]]\ntime = 0.1\ncommand = "mode"\nmode = "hold"\n', fmu_path,
               stop_time=2.0)

    def drained(v):
        v.battery = left
        assert v.params.set("COM_ARM_BAT_MIN", minimum) is None

    f.call(0.2, drained)
    # before the attempt: the bridge's telemetry of the vehicle as it is, and its SYS_STATUS
    statuses = []

    def status(v):
        tm = streams.Telemetry((47.0, 8.0, 400.0), 12, 1000.0, 10.0)
        tm.update(0.9, f.units["plant"], f.controller, v)
        statuses.extend(tm.messages("SYS_STATUS"))

    f.call(0.9, status)
    f.at(1.0, "arm")
    f.run()
    result = f.pending[0].result
    assert (result.accepted, result.reason) == ((True, "") if reason is None
                                                 else (False, reason))
    assert f.vehicle.armed is (reason is None)
    (sys_status,) = statuses
    assert sys_status.battery_remaining == round(100 * left)
    assert bool(sys_status.onboard_control_sensors_health
                & streams.mavlink.MAV_SYS_STATUS_PREARM_CHECK) is (reason is None)


@pytest.mark.parametrize("clockwise", [True, False])
def test_orbit_flies_to_the_circle_then_rounds_it(clockwise, fmu_path):
    f = Flight(UP, fmu_path, stop_time=30.0)
    f.at(4.0, "orbit", x=0.5, y=0.0, radius=0.4, speed=0.1, clockwise=clockwise)
    f.run()
    d = f.d
    assert f.mode_at(f.k_of(4.0)) is FlightMode.ORBIT and f.mode_at(-1) is FlightMode.ORBIT
    # circling from the first point where the reference is on the circle and moves
    ks = [k for k in range(len(d["time"])) if abs(math.hypot(
        d["x_ref"][k] - 0.5, d["y_ref"][k]) - 0.4) < 1e-9 and d["time"][k] > 4.0]
    k0 = next(k for k in ks if math.hypot(d["vx_ref"][k], d["y_ref"][k + 1] - d["y_ref"][k])
              > 0)
    assert ks[-1] == len(d["time"]) - 1 and len(ks) >= len(d["time"]) - k0 - 1
    ang = [math.atan2(d["y_ref"][k], d["x_ref"][k] - 0.5) for k in range(k0, k0 + 20)]
    rate = (math.remainder(ang[-1] - ang[0], 2 * math.pi)) / (19 * T)
    assert rate == pytest.approx(-0.25 if clockwise else 0.25, rel=1e-6)  # speed / radius
    assert d["z_ref"][-1] == d["z"][f.k_of(4.0)]  # the height it was at
    # the vehicle follows it, with the law's lag on a curve (no acceleration fed forward:
    # about 7 cm at 0.21 rad/s, scenarios/tracking.toml)
    later = range(len(d["time"]) - 5 * 14, len(d["time"]))
    assert max(abs(math.hypot(d["x"][k] - 0.5, d["y"][k]) - 0.4) for k in later) < 0.1


def test_set_home_moves_where_a_return_lands(fmu_path):
    f = Flight(UP, fmu_path, stop_time=30.0)
    f.at(4.0, "set_home", x=0.6, y=-0.3)
    f.at(4.5, "rtl")
    f.run()
    assert f.vehicle.home == (0.6, -0.3, 0.0)
    assert not f.vehicle.armed and f.d["z"][-1] == 0.0
    assert math.dist((f.d["x"][-1], f.d["y"][-1]), (0.6, -0.3)) < 0.05


# ---- failsafes --------------------------------------------------------------------------

@pytest.mark.parametrize("action,mode,text", [(1, "stabilized", "Manual control lost: holding"),
                                               (2, "rtl", "Manual control lost: returning"),
                                               (3, "land", "Manual control lost: landing")])
def test_joystick_loss_takes_the_action_of_NAV_RCL_ACT(action, mode, text, fmu_path):
    f = Flight(UP + f"\n[params]\nNAV_RCL_ACT = {action}\nQC_MAN_THR = 0\n", fmu_path,
               stop_time=9.0)
    f.at(4.0, "mode", mode="stabilized")
    _stick(f, 4.0, 5.0, r=200)
    f.run()
    t_last = f.k_of(5.0) * T - T
    loss = f.vehicle.params.values["COM_RC_LOSS_T"]
    t = f.text_time("Manual control lost")
    assert f.texts().count(text) == 1
    # the first point more than COM_RC_LOSS_T after the last stick
    assert t - t_last == pytest.approx(loss, abs=T + 1e-9) and t - t_last > loss
    k = f.k_of(t)
    assert f.d["mode_yaw"][k - 1] == 1.0 and f.d["mode_yaw"][k] == 0.0
    assert f.mode_at(k) is FlightMode(mode)


def test_joystick_loss_with_no_action_keeps_the_last_stick(fmu_path):
    f = Flight(UP + "\n[params]\nNAV_RCL_ACT = 0\nQC_MAN_THR = 0\n", fmu_path, stop_time=8.0)
    f.at(4.0, "mode", mode="stabilized")
    _stick(f, 4.0, 5.0, r=200)
    f.run()
    assert not any("Manual control lost" in t for t in f.texts())
    assert f.d["mode_yaw"][-1] == 1.0


@pytest.mark.parametrize("action,mode", [(0, "hold"), (1, "hold"), (2, "rtl"), (3, "land")])
def test_data_link_loss_takes_the_action_of_NAV_DLL_ACT(action, mode, fmu_path):
    f = Flight(UP + f"\n[params]\nNAV_DLL_ACT = {action}\nCOM_DL_LOSS_T = 5\n", fmu_path,
               stop_time=14.0)
    f.at(3.5, "goto", x=0.5, y=0.0, z=0.5)
    for k in range(f.k_of(1.0), f.k_of(4.0), 14):  # a ground station's 1 Hz heartbeat
        f.at(k * T, "heartbeat")
    f.at(12.0, "heartbeat")
    f.run()
    last = (f.k_of(4.0) - 1) // 14 * 14 * T + f.k_of(1.0) % 14 * T
    lost = [e for e in f.vehicle.texts if e["text"].startswith("Data link lost")]
    if action == 0:
        assert lost == [] and f.mode_at(-1) is FlightMode.HOLD
        return
    assert len(lost) == 1 and lost[0]["t"] - last > 5.0
    assert lost[0]["t"] - last == pytest.approx(5.0, abs=T + 1e-9)
    assert f.mode_at(f.k_of(lost[0]["t"])) is FlightMode(mode)
    assert "Data link regained" in f.texts()


@pytest.mark.parametrize("action,end_x", [(1, 1.2), (2, 0.5), (3, 0.5), (5, 0.5)])
def test_geofence_breach_takes_the_action_of_GF_ACTION(action, end_x, fmu_path):
    f = fly(UP + f"\n[params]\nGF_MAX_HOR_DIST = 0.5\nGF_ACTION = {action}\n", fmu_path,
            (4.0, "goto", {"x": 1.2, "y": 0.0, "z": 0.5}), stop_time=20.0)
    d = f.d
    t = f.text_time("Geofence breached")
    k = f.k_of(t)
    # breached at the first point beyond 0.5 m from home (the start)
    first = next(j for j in range(len(d["x"])) if math.hypot(d["x"][j], d["y"][j]) > 0.5)
    assert k == first
    if action == 1:  # a warning only: it flies on
        assert d["x"][-1] == pytest.approx(end_x, abs=0.03)
    elif action == 2:  # holds at the breach (a little beyond: it was moving)
        assert f.mode_at(k) is FlightMode.HOLD and d["x_ref"][k] == d["x"][k]
        assert 0.5 < d["x"][-1] < 0.8
    elif action == 3:  # back home and down
        assert f.mode_at(k) is FlightMode.RTL and not f.vehicle.armed
        assert math.hypot(d["x"][-1], d["y"][-1]) < 0.05
    else:  # lands where it is (on its way: it was moving), short of the go-to point
        assert f.mode_at(k) is FlightMode.LAND and not f.vehicle.armed
        assert 0.5 < d["x"][-1] < 1.15 and d["z"][-1] == 0.0
        assert set(d["x_ref"][k:]) <= {d["x"][k], d["x"][-1]}


def test_geofence_height(fmu_path):
    f = fly(UP + "\n[params]\nGF_MAX_VER_DIST = 0.8\n", fmu_path,
            (4.0, "goto", {"x": 0.0, "y": 0.0, "z": 1.5}), stop_time=12.0)
    k = f.k_of(f.text_time("Geofence breached: holding"))
    assert f.d["z"][k] > 0.8 >= f.d["z"][k - 1]
    assert max(f.d["z"]) < 1.0


# the zones of the fence tests, as [fence] text, and where the vehicle breaches each when
# it flies from home along +x at y = 0, worked out by hand from the geometry: the square
# |x|, |y| < 0.5 (inclusion: out from x >= 0.5), the square 0.6 < x < 1.0 (exclusion: in
# from x > 0.6), the circle of radius 0.5 around home (out from x >= 0.5) and the circle
# of radius 0.4 around (1.0, 0) (in from x > 0.6)
ZONES = {
    "inclusion polygon": ("polygons = [{ inclusion = true, vertices = [[-0.5, -0.5], "
                          "[0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]] }]", 0.5),
    "exclusion polygon": ("polygons = [{ inclusion = false, vertices = [[0.6, -0.5], "
                          "[1.0, -0.5], [1.0, 0.5], [0.6, 0.5]] }]", 0.6),
    "inclusion circle": ("circles = [{ inclusion = true, x = 0.0, y = 0.0, radius = 0.5 }]",
                         0.5),
    "exclusion circle": ("circles = [{ inclusion = false, x = 1.0, y = 0.0, radius = 0.4 }]",
                         0.6),
}


@pytest.mark.parametrize("zone", list(ZONES))
@pytest.mark.parametrize("action", [1, 2, 3, 5])
def test_a_breach_of_each_zone_kind_takes_the_action_of_GF_ACTION(zone, action, fmu_path):
    body, edge = ZONES[zone]
    f = fly(UP + f"\n[params]\nGF_ACTION = {action}\n\n[fence]\n{body}\n", fmu_path,
            (4.0, "goto", {"x": 1.2, "y": 0.0, "z": 0.5}),
            stop_time={1: 10.0, 2: 20.0, 3: 22.0, 5: 14.0}[action])
    d = f.d
    k = f.k_of(f.text_time("Geofence breached"))
    # the first recorded point past the zone's edge (y stays 0 within a millimetre)
    first = next(j for j in range(len(d["x"])) if d["x"][j] > edge)
    assert k == first and abs(d["y"][k]) < 1e-3
    if action == 1:  # a warning (once per breach: it goes straight through): it flies on
        assert sum("Geofence breached" in t for t in f.texts()) == 1
        assert set(d["flight_mode"][k:]) == {MODES.index(FlightMode.HOLD)}
        assert d["x_ref"][-1] == pytest.approx(1.2, abs=1e-9)
    elif action == 2:  # holds where each breach was seen (it overshoots: it was moving,
        # and may leave the zone and breach again)
        for b in [f.k_of(e["t"]) for e in f.vehicle.texts if "Geofence" in e["text"]]:
            assert f.mode_at(b) is FlightMode.HOLD and d["x_ref"][b] == d["x"][b]
        assert d["x_ref"][-1] == d["x"][b] and abs(d["x"][-1] - d["x"][b]) < 0.05
    elif action == 3:  # home (no rally points) and down
        assert f.mode_at(k) is FlightMode.RTL and not f.vehicle.armed
        assert math.hypot(d["x"][-1], d["y"][-1]) < 0.05 and d["z"][-1] == 0.0
    else:  # down where it is
        assert f.mode_at(k) is FlightMode.LAND and not f.vehicle.armed
        assert edge < d["x"][-1] < 1.15 and d["z"][-1] == 0.0


@pytest.mark.parametrize("expected,action,goto_x,ok", [
    ("return", 3, 1.2, True), ("hold", 3, 1.2, False), ("no breach", 3, 0.3, True),
    ("return", 3, 0.3, False), ("warning", 1, 1.2, True),
])
def test_the_fence_action_criterion(expected, action, goto_x, ok, fmu_path):
    """[expect] fence_action: the first breach's action, from a flown run's report."""
    text = UP + f"""
[params]
GF_ACTION = {action}

[fence]
circles = [{{ x = 0.0, y = 0.0, radius = 0.5 }}]

[expect]
completes = false
fence_action = "{expected}"
"""
    f = fly(text, fmu_path, (4.0, "goto", {"x": goto_x, "y": 0.0, "z": 0.5}), stop_time=8.0)
    summary = {"status": "completed", "reason": "", "peak": {}, "vehicle": f.vehicle.report()}
    (check,) = [c for c in evaluate(f.scenario, summary) if c.name == "geofence breach action"]
    assert check.passed is ok, check


def test_the_fence_action_criterion_takes_every_action_the_vehicle_reports():
    """[expect] fence_action's values are "no breach" and the names of GF_ACTION's
    actions, as the vehicle's report writes them (vehicle.FENCE_ACTIONS): the scenario's
    list is written out for its schema and messages, and fails this when an action is
    added to one and not the other."""
    import typing

    from quadcosim.cosim.vehicle import FENCE_ACTIONS

    annotation = Expect.model_fields["fence_action"].annotation
    (literal,) = [a for a in typing.get_args(annotation) if a is not type(None)]
    assert typing.get_origin(literal) is typing.Literal
    assert list(typing.get_args(literal)) == ["no breach", *FENCE_ACTIONS.values()]


def test_the_fence_is_inside_every_inclusion_zone_and_outside_every_exclusion_zone():
    # an L-shaped (concave) polygon: the unit square less its top-right quarter
    ell = FenceZone(True, ((0, 0), (1, 0), (1, 0.5), (0.5, 0.5), (0.5, 1), (0, 1)))
    assert ell.contains(0.25, 0.75) and ell.contains(0.75, 0.25)
    assert not ell.contains(0.75, 0.75)  # the notch
    assert not ell.contains(1.5, 0.25) and not ell.contains(-0.1, 0.5)
    circle = FenceZone(True, center=(2.0, 0.0), radius=1.5)
    hole = FenceZone(False, center=(0.25, 0.25), radius=0.1)
    fence = Fence((ell, circle, hole))
    assert fence.inside(0.75, 0.25)  # in both inclusion zones, out of the hole
    assert not fence.inside(0.25, 0.75)  # in the L, not in the circle (x < 0.5)
    assert not fence.inside(0.25, 0.25)  # in both, but in the hole
    assert not fence.inside(3.0, 0.0)  # in the circle only
    assert Fence().inside(1e3, -1e3)  # no zones: anywhere
    assert FenceZone(True, ((0, 0), (1, 0))).problem().startswith("a polygon needs at least 3")
    assert FenceZone(False, center=(0, 0), radius=0.0).problem().startswith("circle radius")


def test_a_zone_and_the_distance_from_home_together(fmu_path):
    # the larger inclusion circle lets it go to 0.9 m; GF_MAX_HOR_DIST = 0.7 stops it first
    f = fly(UP + "\n[params]\nGF_MAX_HOR_DIST = 0.7\n\n[fence]\ncircles = [{ x = 0.0, "
            "y = 0.0, radius = 0.9 }]\n", fmu_path,
            (4.0, "goto", {"x": 1.2, "y": 0.0, "z": 0.5}), stop_time=9.0)
    k = f.k_of(f.text_time("Geofence breached: holding"))
    assert k == next(j for j in range(len(f.d["x"])) if f.d["x"][j] > 0.7)


def test_a_fence_that_leaves_the_vehicle_outside_is_refused_in_flight(fmu_path):
    away = Fence((FenceZone(True, center=(5.0, 5.0), radius=1.0),))
    f = Flight(UP, fmu_path, stop_time=6.0)
    f.at(0.2, "set_fence", fence=away)  # on the ground: taken
    f.at(0.3, "clear_fence")  # (arming outside it would be refused)
    f.at(4.0, "set_fence", fence=away)  # in the air, outside it: refused
    f.at(4.5, "param", name="GF_ACTION", value=0)
    f.at(5.0, "set_fence", fence=away)  # no fence action: taken
    f.run()
    ground, _, air, _, no_action = (p.result for p in f.pending)
    assert ground.accepted and no_action.accepted
    assert not air.accepted and air.reason == ("Geofence invalid, doesn't contain current "
                                               "vehicle position")
    assert f.vehicle.fence == away


def test_arming_outside_the_fence_is_refused_unless_GF_ACTION_is_none(fmu_path):
    away = Fence((FenceZone(True, center=(5.0, 5.0), radius=1.0),))
    f = Flight("[params]\nGF_ACTION = 1\n", fmu_path, stop_time=2.0)
    f.at(0.2, "set_fence", fence=away)
    f.at(0.5, "arm")
    f.at(0.8, "param", name="GF_ACTION", value=0)
    f.at(1.0, "arm")
    f.run()
    _, refused, _, armed = (p.result for p in f.pending)
    assert refused.reason == "Arming denied: vehicle outside geofence"
    assert armed.accepted and f.vehicle.armed


@pytest.mark.parametrize("rtl_type,goto_x,land_x", [
    (0, 1.2, 1.5),  # the rally point (0.3 m away) is closer than home (1.2 m)
    (0, 0.3, 0.0),  # home (0.3 m) is closer than the rally point (1.2 m)
    (1, 0.3, 1.5),  # a rally point whenever there is one
])
def test_a_return_lands_at_the_closest_of_home_and_the_rally_points(rtl_type, goto_x, land_x,
                                                                    fmu_path):
    text = UP + f"""
[params]
RTL_TYPE = {rtl_type}

[rally]
points = [{{ x = 1.5, y = 0.0, z = 0.5 }}, {{ x = -3.0, y = 2.0 }}]
"""
    f = fly(text, fmu_path, (4.0, "goto", {"x": goto_x, "y": 0.0, "z": 0.5}),
            (9.0, "rtl", {}), stop_time=24.0)
    assert ("Returning to launch" if land_x == 0.0 else "Returning to rally point 0") \
        in f.texts()
    assert not f.vehicle.armed and f.d["z"][-1] == 0.0
    assert math.dist((f.d["x"][-1], f.d["y"][-1]), (land_x, 0.0)) < 0.05


@pytest.mark.parametrize("delay", [3.0, -1.0])
def test_COM_DISARM_LAND_disarms_that_long_after_touchdown_or_never(delay, fmu_path):
    text = UP + f"""
[params]
COM_DISARM_LAND = {delay}

[[script]]
time = 5.0
command = "land"
"""
    f = fly(text, fmu_path, stop_time=14.0)
    d = f.d
    # independent: the first point from which the plant stays on the ground (z < 0.01 and
    # |vz| < 0.05)
    k_ground = next(k for k in range(f.k_of(5.0), len(d["time"]))
                    if all(d["z"][j] < 0.01 and abs(d["vz"][j]) < 0.05
                           for j in range(k, len(d["time"]))))
    if delay > 0:
        t_dis = f.text_time("Landing detected, disarmed")
        assert t_dis - d["time"][k_ground] == pytest.approx(delay, abs=T + 1e-9)
        assert d["armed"][f.k_of(t_dis) - 1] == 1.0 and d["armed"][f.k_of(t_dis)] == 0.0
    else:  # landed after a second, armed still
        t_landed = f.text_time("Landing detected")
        assert t_landed - d["time"][k_ground] == pytest.approx(1.0, abs=T + 1e-9)
        assert f.vehicle.armed and d["armed"][-1] == 1.0
        assert f.vehicle.landed is LandedState.ON_GROUND
        assert not any("disarmed" in t for t in f.texts())


@pytest.mark.parametrize("action,modes", [
    (0, (FlightMode.HOLD, FlightMode.HOLD)),  # warnings only
    (2, (FlightMode.LAND, FlightMode.LAND)),  # land at the critical level
    (3, (FlightMode.RTL, FlightMode.LAND)),  # return at critical, land at emergency
])
def test_the_battery_failsafe_takes_the_action_of_COM_LOW_BAT_ACT(action, modes, fmu_path):
    # the documented pack: empty after QC_BAT_FLT_T = 20 s armed, ten times slower
    # disarmed; armed at 0.5 s: left(t) = 1 - (0.5 * 0.1 + (t - 0.5)) / 20, so below
    # BAT_LOW_THR 0.15 after t = 17.45 s, BAT_CRIT_THR 0.07 after 19.05 s and
    # BAT_EMERGEN_THR 0.05 after 19.45 s
    f = fly(UP + f"\n[params]\nQC_BAT_FLT_T = 20.0\nCOM_LOW_BAT_ACT = {action}\n", fmu_path,
            stop_time=21.0)
    for what, t in (("Battery low", 17.45), ("Battery critical", 19.05),
                    ("Battery emergency", 19.45)):
        assert f.text_time(what) == pytest.approx(t, abs=T + 1e-9), what
    k_crit, k_emer = (f.k_of(f.text_time(w)) for w in ("Battery critical", "Battery emergency"))
    assert f.mode_at(k_crit - 1) is FlightMode.HOLD
    assert (f.mode_at(k_crit), f.mode_at(k_emer)) == modes
    assert f.vehicle.battery == 0.0  # left(21) < 0: empty
    low = next(e for e in f.vehicle.texts if e["text"] == "Battery low")
    assert low["severity"] == "warning"


# ---- refusals ---------------------------------------------------------------------------

def test_disarm_in_the_air_is_refused_in_the_summary(fmu_path, tmp_path):
    text = UP + """
[[script]]
time = 5.0
command = "disarm"
"""
    s = loads(text, "<test>", stop_time=7.0)
    out = run_scenario(s, tmp_path, progress=False, figures=False, fmu=fmu_path)
    cmds = out.summary["vehicle"]["commands"]
    assert cmds[-1] == {"t": 5.0, "command": "disarm", "args": {"force": False},
                        "accepted": False, "reason": "Disarming denied: in the air"}
    assert out.data["z"][-1] == pytest.approx(0.5, abs=0.02)  # still flying
    assert "Disarming denied: in the air" in (tmp_path / "summary.json").read_text()


REFUSALS = [
    # (t, command, args, reason); the vehicle starts on the ground, disarmed, then flies
    (0.2, "land", {}, "Land denied: not armed"),
    (0.2, "rtl", {}, "Return denied: not armed"),
    (0.2, "mission", {}, "Mission denied: no mission"),
    (0.2, "goto", {"x": 0.0, "y": 0.0, "z": 1.0}, "Reposition denied: not armed"),
    (0.2, "takeoff", {"altitude": 500.0}, "Takeoff denied: altitude 500.00 m"),
    (0.2, "takeoff", {"altitude": math.inf}, "Takeoff denied: altitude not finite"),
    (0.2, "mode", {"mode": "sport"}, "Unknown mode 'sport'"),
    (0.2, "set_mission", {"items": [MissionItem(2000.0, 0.0, 1.0)]},
     "Mission rejected: item 0: position out of range (more than 1000 m away)"),
    (0.2, "set_mission", {"items": [MissionItem(None, 0.0, 1.0)]},
     "Mission rejected: item 0: x is missing"),
    (0.2, "set_mission", {"items": [MissionItem(kind=ItemKind.SPEED, speed=50.0)]},
     "Mission rejected: item 0: speed = 50 is outside [0.01, 5]"),
    (0.2, "param", {"name": "NAV_RCL_ACT", "value": 4},
     "param rejected: NAV_RCL_ACT: 4 is outside [0, 3]"),
    (0.2, "param", {"name": "GF_ACTION", "value": 4},
     "param rejected: GF_ACTION: 4 is not one of 0, 1, 2, 3, 5"),
    (0.2, "param", {"name": "QC_M_PHI2", "value": 5.0},
     "param rejected: QC_M_PHI2: M_phi1 = 2 must be >= 2 M_phi2 = 10, (42)"),
    (0.2, "speed", {"speed": math.nan}, "Speed denied: speed not finite"),
    (0.2, "speed", {"speed": 50.0}, "Speed denied: QC_MIS_SPEED: 50 is outside [0.01, 5]"),
    (0.2, "manual_control", {"x": 0, "y": 0, "z": 2000, "r": 0}, "Manual control out of range"),
    (0.2, "axes", {"modes": {"yaw": "hand"}}, "mode of 'yaw' must be 'auto' or 'manual', got "
                                              "'hand'"),
    (0.2, "goto", {"x": 0.0}, "Reposition denied: not armed"),
    (0.2, "arm", {"now": True}, "arm: got an unexpected keyword argument 'now'"),
    (0.2, "orbit", {"radius": 1.0}, "Orbit denied: not armed"),
    (0.2, "takeoff", {"yaw": 1e15}, "Takeoff denied: yaw out of range"),
    (4.0, "arm", {}, None),  # armed already: accepted, nothing to do
    (4.0, "rtl", {"force": True}, "rtl: got an unexpected keyword argument 'force'"),
    (4.0, "goto", {"x": 0.0, "y": 0.0, "z": 500.0}, "Reposition denied: out of range"),
    (4.0, "goto", {"x": math.nan, "y": 0.0, "z": 1.0}, "Reposition denied: position not finite"),
    (4.0, "goto", {"x": 0.0, "y": 0.0, "z": 1.0, "psi": 1e15}, "Reposition denied: out of range"),
    (4.0, "disarm", {}, "Disarming denied: in the air"),
    (4.0, "orbit", {"radius": 500.0}, "Orbit denied: radius 500 m outside [0.1, 100]"),
    (4.0, "orbit", {"x": math.nan}, "Orbit denied: not finite"),
    (4.0, "orbit", {"speed": 9.0}, "Orbit denied: speed 9 m/s outside [0.01, 5]"),
    (4.0, "orbit", {"x": 5000.0}, "Orbit denied: out of range"),
    (4.0, "set_home", {"x": math.inf}, "Set home denied: position not finite or out of range"),
]


def test_every_refusal_has_a_reason_and_changes_nothing(fmu_path):
    f = Flight(UP, fmu_path, stop_time=6.0)
    for t, command, args, _ in REFUSALS:
        f.at(t, command, **args)
    f.run()
    for (_t, command, _args, reason), p in zip(REFUSALS, f.pending, strict=True):
        if reason is None:
            assert p.result.accepted, (command, p.result)
        else:
            assert (p.result.accepted, p.result.reason) == (False, reason), command
            if command != "manual_control":  # a stream: counted, not told
                assert reason in f.texts()  # what a ground station is told
    assert f.vehicle.counters["manual_out_of_range"] == 1
    # none of it changed the flight: takeoff to 0.5 m, holding at the start
    assert f.pos(-1) == pytest.approx((0.0, 0.0, 0.5), abs=0.02)
    assert f.vehicle.armed and f.mode_at(-1) is FlightMode.HOLD
    logged = [c["command"] for c in f.vehicle.log]
    assert "manual_control" not in logged and logged.count("goto") == 5


def test_arming_in_the_air_needs_force(fmu_path):
    """Disarmed in the air by force (it falls), it cannot be armed again without force."""
    text = "[initial]\nz = 2.0\n\n[reference]\nz = 2.0\n\n[params]\nQC_ACC_RAD = 0.1\n"
    f = Flight(text, fmu_path, stop_time=1.5)
    f.at(0.2, "disarm", force=True)
    f.at(0.3, "arm")
    f.at(0.4, "arm", force=True)
    f.run()
    assert [p.result.accepted for p in f.pending] == [True, False, True]
    assert f.pending[1].result.reason == "Arming denied: not on the ground"
    assert f.d["armed"][f.k_of(0.25)] == 0.0 and f.d["armed"][-1] == 1.0


def test_return_on_the_ground_is_refused(fmu_path):
    f = fly("[params]\nQC_ACC_RAD = 0.1\n", fmu_path, (0.5, "arm", {}), (1.0, "rtl", {}),
            stop_time=2.0)
    assert f.pending[1].result.reason == "Return denied: landed"


def test_a_gain_parameter_reaches_the_controller_at_that_point(fmu_path):
    f = Flight(UP, fmu_path, stop_time=4.0)
    seen = []
    f.at(2.0, "param", name="QC_A_Z1", value=3.0)
    f.call(2.0 + T, lambda v: seen.append(f.controller.gains.a_z1))
    f.call(2.0, lambda v: seen.append(f.controller.gains.a_z1))
    f.run()
    assert seen == [2.08, 3.0]


# ---- bad scenario files -------------------------------------------------------------------

BAD = [
    ('command = "fly"', "key 'script.0.command': Input should be 'arm', 'disarm', 'takeoff', "
                        "'land', 'rtl', 'hold', 'goto', 'mission' or 'mode' (got 'fly')"),
    ('command = "goto"\nx = 1.0', "key 'script.0': command 'goto' needs x, y and z "
                                  "(missing y, z)"),
    ('command = "takeoff"\naltitude = 50.0', "key 'script.0.altitude': Input should be less "
                                             "than or equal to 20 (got 50.0)"),
    ('command = "takeoff"\nx = 1.0', "key 'script.0': command 'takeoff' takes altitude, psi, "
                                     "not x"),
    ('command = "land"\naltitude = 1.0', "key 'script.0': command 'land' takes no arguments, "
                                         "not altitude"),
    ('command = "mode"', "key 'script.0': command 'mode' needs mode = one of manual, "
                         "stabilized, altctl, posctl, offboard, takeoff, hold, mission, rtl, "
                         "land"),
    ('command = "mode"\nmode = "sport"', "key 'script.0.mode': Input should be 'manual', "),
    ('altitude = 1.0', "key 'script.0': altitude without a command (command = ...)"),
    ('command = "goto"\nx = 1.0\ny = 0.0\nz = 500.0', "key 'script.0.z': Input should be less "
                                                     "than or equal to 100 (got 500.0)"),
    ('command = "goto"\nx = nan\ny = 0.0\nz = 1.0', "key 'script.0.x': Input should be a "
                                                   "finite number (got nan)"),
    ('command = "arm"\nforce = "yes please"', "key 'script.0.force': Input should be a valid "
                                              "boolean"),
    ('command = "hold"\nreference = { z = 1.0 }',
     "key 'script.0.reference': the vehicle flies this scenario: move it with command = "
     "\"goto\""),
]
BAD_MISSION = [
    ("items = []", "key 'mission.items': List should have at least 1 item after validation"),
    ("items = [{ x = 1.0, y = 0.5 }]", "missing key 'mission.items.0.z'"),
    ("items = [{ x = 1.0, y = 0.5, z = 1.0, wait = 2 }]",
     "unknown key 'mission.items.0.wait'"),
    ("items = [{ x = 1.0, y = 0.5, z = -1.0 }]",
     "key 'mission.items.0.z': Input should be greater than or equal to 0 (got -1.0)"),
    ("items = [{ x = 5000.0, y = 0.5, z = 1.0 }]",
     "key 'mission.items.0': x, y more than 1000 m away"),
    ("items = [{ x = 1.0, y = 0.5, z = 1.0, speed = 0 }]",
     "key 'mission.items.0.speed': Input should be greater than or equal to 0.01 (got 0)"),
    ("items = [{ x = 1.0, y = 0.5, z = 1.0, loiter = -1 }]",
     "key 'mission.items.0.loiter': Input should be greater than or equal to 0 (got -1)"),
    ("items = [{ x = 1.0, y = 0.5, z = 1.0, acceptance_radius = 100 }]",
     "key 'mission.items.0.acceptance_radius': Input should be less than or equal to 10"),
    ("items = [{ x = 1.0, y = 0.5, z = 1.0 }]\nspeed = -2",
     "key 'mission.speed': Input should be greater than or equal to 0.01 (got -2)"),
    ("items = [[1.0, 0.5, 1.0]]", "key 'mission.items.0': Input should be a valid dictionary"),
]


BAD_FENCE = [
    ("[fence]\npolygons = [{ vertices = [[0, 0], [1, 0]] }]",
     "key 'fence.polygons.0.vertices': List should have at least 3 items after validation"),
    ("[fence]\npolygons = [{ vertices = [[0, 0], [1, 0], [nan, 1]] }]",
     "key 'fence.polygons.0.vertices.2.0': Input should be a finite number (got nan)"),
    ("[fence]\npolygons = [{ vertices = [[0, 0], [1, 0], [1, 2, 3]] }]",
     "key 'fence.polygons.0.vertices.2': Tuple should have at most 2 items"),
    ("[fence]\ncircles = [{ x = 0, y = 0, radius = -1 }]",
     "key 'fence.circles.0.radius': Input should be greater than 0 (got -1)"),
    ("[fence]\ncircles = [{ x = 0, y = 0 }]", "missing key 'fence.circles.0.radius'"),
    ("[fence]\ncircles = [{ x = 0, y = 0, radius = 1, inclusion = 3 }]",
     "key 'fence.circles.0.inclusion': Input should be a valid boolean"),
    ("[fence]\ncircles = [{ x = 5000, y = 0, radius = 1 }]",
     "key 'fence.circles.0.x': Input should be less than or equal to 1000 (got 5000)"),
    ("[fence]\ncircles = [{ x = 800, y = 800, radius = 1 }]",  # each within, not both
     "key 'fence.circles.0': circle centre more than 1000 m away"),
    ("[fence]\npolygons = [{ vertices = [[0, 0], [900, 900], [0, 900]] }]",
     "key 'fence.polygons.0': vertex 1 more than 1000 m away"),
    ("[fence]\npolygons = []", "key 'fence': a [fence] needs polygons or circles"),
    ("[fence]\nzones = []", "unknown key 'fence.zones'"),
    ("[rally]\npoints = []",
     "key 'rally.points': List should have at least 1 item after validation"),
    ("[rally]\npoints = [{ x = 1.0, z = 1.0 }]", "missing key 'rally.points.0.y'"),
    ("[rally]\npoints = [{ x = 1.0, y = 0.0, z = -1.0 }]",
     "key 'rally.points.0.z': Input should be greater than or equal to 0 (got -1.0)"),
    ("[rally]\npoints = [{ x = 1.0, y = 0.0 }, { x = 800, y = 800 }]",  # each within
     "key 'rally': rally point 1: out of range"),
    ("[params]\nRTL_TYPE = 2", "key 'params': RTL_TYPE: 2 is outside [0, 1]"),
    ("[params]\nCOM_DISARM_LAND = 30", "key 'params': COM_DISARM_LAND: 30 is outside"),
    ("[params]\nCOM_LOW_BAT_ACT = 1", "key 'params': COM_LOW_BAT_ACT: 1 is not one of 0, 2, 3"),
]


@pytest.mark.parametrize("body,message", BAD_FENCE)
def test_a_malformed_fence_or_rally_point_is_one_line_and_exit_2(body, message, tmp_path):
    _one_line_exit_2(body + "\n", message, tmp_path)


@pytest.mark.parametrize("body,message", BAD)
def test_a_malformed_script_command_is_one_line_and_exit_2(body, message, tmp_path):
    _one_line_exit_2(f"[[script]]\ntime = 1.0\n{body}\n", message, tmp_path)


@pytest.mark.parametrize("body,message", BAD_MISSION)
def test_a_malformed_mission_item_is_one_line_and_exit_2(body, message, tmp_path):
    _one_line_exit_2(f"[mission]\n{body}\n", message, tmp_path)


@pytest.mark.parametrize("body,message", [
    ("[params]\nNAV_RCL_ACT = 9", "key 'params': NAV_RCL_ACT: 9 is outside [0, 3]"),
    ("[params]\nQC_A_Z1 = 3.0", "key 'params': QC_A_Z1 is a gain of the law: set "
                                "controller.a_z1"),
    ("[params]\nNO_SUCH = 1", "key 'params': unknown parameter NO_SUCH"),
    ("[params]\nCOM_DL_LOSS_T = 7.5", "key 'params': COM_DL_LOSS_T: 7.5 is not an integer"),
    ('[params]\nRTL_RETURN_ALT = "high"', "key 'params.RTL_RETURN_ALT': Input should be a "
                                          "valid number"),
    ("[mission]\nitems = [{ x = 1.0, y = 0.5, z = 1.0 }]\n\n[reference.trajectory]\n"
     "type = \"hold\"", "key 'reference.trajectory': the vehicle flies this scenario"),
    ("[expect]\nmission_reached = true\n\n[[script]]\ntime = 1\ncommand = \"arm\"",
     "key 'expect.mission_reached': there is no [mission] to check"),
    ("[expect]\nhome_within = 0.1", "key 'expect.home_within': there is no vehicle"),
    ("[expect]\nfence_action = \"hold\"", "key 'expect.fence_action': there is no vehicle"),
    ("[fence]\ncircles = [{ x = 0, y = 0, radius = 1 }]\n\n[expect]\nfence_action = \"rtl\"",
     "key 'expect.fence_action': Input should be 'no breach', 'none', 'warning', 'hold', "
     "'return' or 'land'"),
])
def test_bad_params_and_criteria_are_one_line_and_exit_2(body, message, tmp_path):
    _one_line_exit_2(body + "\n", message, tmp_path)


# each thing that makes a vehicle fly a scenario, as a scenario's text, and as the
# messages name it
VEHICLE_MAKERS = {
    "script command": '[[script]]\ntime = 1.0\ncommand = "arm"\n',
    "[mission]": "[mission]\nitems = [{ x = 1.0, y = 0.5, z = 1.0 }]\n",
    "[fence]": "[fence]\ncircles = [{ x = 0, y = 0, radius = 5 }]\n",
    "[rally]": "[rally]\npoints = [{ x = 1.0, y = 0.0, z = 0.0 }]\n",
    "[params]": "[params]\nNAV_RCL_ACT = 2\n",
}


def test_the_vehicle_messages_name_everything_that_makes_a_vehicle():
    """Each of the five makes a vehicle fly the scenario on its own (so that a
    [reference.trajectory] beside it is refused), and the messages of a scenario without
    a vehicle, and of one with, name all five. Fails with the wordings of before, which
    named two or three of them, each message others."""
    assert not loads('name = "m"\n', "m.toml").has_vehicle
    no_vehicle = []  # the messages of the criteria that need one
    for expect in ("home_within = 0.1", 'fence_action = "hold"'):
        with pytest.raises(ScenarioError) as e:
            loads(f'name = "m"\n[expect]\n{expect}\n', "m.toml")
        no_vehicle.append(e.value.lines[0])
    for name, text in VEHICLE_MAKERS.items():
        assert loads(f'name = "m"\n{text}', "m.toml").has_vehicle, name
        with pytest.raises(ScenarioError) as e:
            loads(f'name = "m"\n{text}[reference.trajectory]\ntype = "hold"\n', "m.toml")
        assert "key 'reference.trajectory'" in e.value.lines[0]
        for m in [e.value.lines[0], *no_vehicle]:
            assert name in m, (name, m)


def _one_line_exit_2(text: str, message: str, tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as e:
        load(path)
    assert len(e.value.lines) == 1, e.value.lines
    assert e.value.lines[0].startswith(f"{path}: {message}"), e.value.lines[0]


def test_the_cli_prints_one_line_and_exits_2(tmp_path):
    (tmp_path / "s.toml").write_text('[[script]]\ntime = 1.0\ncommand = "goto"\nx = 1.0\n')
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "run", "s.toml"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr == ("quadcosim: s.toml: key 'script.0': command 'goto' needs x, y and "
                           "z (missing y, z)\n")
