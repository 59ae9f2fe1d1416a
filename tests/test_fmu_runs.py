"""Whole runs of the FMU: hover, Model Exchange against Co-Simulation, saved states,
ground contact, independent instances, variable steps."""

from __future__ import annotations

import numpy as np
import pytest
from fmpy import simulate_fmu

from quadcosim.fmu.plant import Plant

from conftest import hover_speed

T = 1 / 14
POSE = ["x", "y", "z", "psi", "theta", "phi"]
STATE = POSE + ["vx", "vy", "vz", "p", "q", "r", "w1", "w2", "w3", "w4"]


@pytest.mark.parametrize("tau_motor", [0.0, 0.02])
def test_hover_equilibrium_holds_still(fmu_path, tau_motor):
    """w_i = sqrt(m g / (4 k)) carries the weight exactly, (5) and (20): nothing moves."""
    wh = hover_speed()
    start = {"x0": 0.5, "y0": -0.25, "z0": 1.0, "psi0": 0.3}
    with Plant({**start, "w_init": wh, "tau_motor": tau_motor}, fmu=fmu_path) as plant:
        plant.set_inputs([wh] * 4)
        for n in range(1, 141):  # 10 s
            plant.step_to(n * T)
            pose = plant.get(POSE)
            assert pose == pytest.approx([0.5, -0.25, 1.0, 0.3, 0.0, 0.0], abs=1e-9)
        assert plant.time == 10.0


def _piecewise_commands(n_steps, seed):
    rng = np.random.default_rng(seed)
    wh = hover_speed()
    return wh + rng.uniform(-15.0, 15.0, size=(n_steps, 4))


def test_model_exchange_with_cvode_agrees_with_co_simulation(fmu_path):
    """The same piecewise-constant motor commands through fmpy's CVode (ME) and through
    the FMU's own RK4 (CS) give the same trajectory to 1e-6."""
    n_steps = 42  # 3 s
    commands = _piecewise_commands(n_steps, seed=5)
    # 100 RK4 steps per 1/14 s, whose truncation error is far inside the 1e-6 (the
    # default step's accuracy is the subject of bench/bench_fmu_substeps.py)
    start = {"z0": 20.0, "w_init": hover_speed(), "tau_motor": 0.03, "psi0": 0.2,
             "solver_step": T / 100}
    # input signal for fmpy: steps at the communication points (time repeated)
    rows = []
    for n in range(n_steps):
        rows.append((n * T, *commands[n]))
        rows.append(((n + 1) * T, *commands[n]))
    names = ["w1_cmd", "w2_cmd", "w3_cmd", "w4_cmd"]
    signals = np.array(rows, dtype=[("time", float)] + [(nm, float) for nm in names])
    me = simulate_fmu(str(fmu_path), fmi_type="ModelExchange", start_values=start,
                      input=signals, output=STATE, stop_time=n_steps * T, output_interval=T,
                      relative_tolerance=1e-11, solver="CVode")
    times = np.round(me["time"] / T).astype(int)
    cs = {}
    with Plant(start, fmu=fmu_path) as plant:
        for n in range(n_steps):
            plant.set_inputs(commands[n])
            plant.step_to((n + 1) * T)
            cs[n + 1] = plant.get(STATE)
    compared, worst = 0, 0.0
    for i, k in enumerate(times):
        if k in cs and np.isclose(me["time"][i], k * T, atol=1e-9):
            diff = max(abs(me[nm][i] - v) for nm, v in zip(STATE, cs[k], strict=True))
            assert diff < 1e-6, f"t = {k}T: ME and CS differ by {diff}"
            worst = max(worst, diff)
            compared += 1
    assert compared >= n_steps - 1
    print(f"largest ME-CS difference: {worst:.2e}")
    # the motion is not trivial
    assert max(abs(cs[n_steps][3]), abs(cs[n_steps][4]), abs(cs[n_steps][5])) > 0.05


def _run(plant, commands, first, last):
    out = []
    for n in range(first, last):
        plant.set_inputs(commands[n])
        plant.step_to((n + 1) * T)
        out.append(plant.get(STATE))
    return out


def test_saved_state_continues_bit_identically(fmu_path):
    commands = _piecewise_commands(84, seed=9)  # 6 s
    start = {"z0": 5.0, "w_init": hover_speed()}
    with Plant(start, fmu=fmu_path) as plant:
        _run(plant, commands, 0, 42)  # to t = 3 s
        state = plant.get_state()
        blob = plant.serialize(state)
        first = _run(plant, commands, 42, 84)
        plant.set_state(state, 42 * T)
        again = _run(plant, commands, 42, 84)
        plant.free_state(state)
    assert again == first  # bit-identical, not approximately equal
    # a serialized state restores into another instance, with the same continuation
    with Plant(start, fmu=fmu_path, instance_name="other") as other:
        st = other.deserialize(blob)
        other.set_state(st, 42 * T)
        assert _run(other, commands, 42, 84) == first
        other.free_state(st)


def test_instances_are_independent(fmu_path):
    a_cmd = _piecewise_commands(28, seed=1)
    b_cmd = _piecewise_commands(28, seed=2)
    start = {"z0": 5.0, "w_init": hover_speed()}
    with Plant(start, fmu=fmu_path) as a:
        alone = _run(a, a_cmd, 0, 28)
    with Plant(start, fmu=fmu_path, instance_name="a") as a, \
            Plant({**start, "m": 0.6}, fmu=fmu_path, instance_name="b") as b:
        inter_a, inter_b = [], []
        for n in range(28):
            inter_a += _run(a, a_cmd, n, n + 1)
            inter_b += _run(b, b_cmd, n, n + 1)
    assert inter_a == alone
    assert inter_b != alone


_FRESH_PROCESS = """
import json, sys
from quadcosim.fmu.plant import Plant
fmu, start, commands, T, state = json.loads(sys.stdin.read())
out = []
with Plant(start, fmu=fmu) as plant:
    for n, c in enumerate(commands):
        plant.set_inputs(c)
        plant.step_to((n + 1) * T)
        out.append(plant.get(state))
print(json.dumps(out))
"""


def test_a_kept_library_starts_a_plant_as_a_new_process_does(fmu_path):
    """Closing a plant keeps its FMU's library loaded for the next one (fmu.plant._IDLE).
    After a first plant that ends far from where the second starts, the second, on the
    kept library, flies as a plant in a new process (a fresh load of the library) does, to
    the bit: a state carried over, in the instance or in the library, would show."""
    import json
    import subprocess
    import sys

    commands = _piecewise_commands(42, seed=3).tolist()
    start = {"z0": 0.0, "w_init": 0.0, "x0": 0.25}  # on the ground, motors still
    with Plant({"z0": 3.0, "m": 0.6, "w_init": hover_speed()}, fmu=fmu_path) as first:
        _run(first, [[w * 1.2 for w in c] for c in commands], 0, 42)
        kept = first._slave
    with Plant(start, fmu=fmu_path) as second:
        assert second._slave is kept  # the library kept, not loaded again
        here = _run(second, commands, 0, 42)
    proc = subprocess.run([sys.executable, "-c", _FRESH_PROCESS], text=True, timeout=120,
                          input=json.dumps([str(fmu_path), start, commands, T, STATE]),
                          capture_output=True, check=True)
    assert json.loads(proc.stdout) == here


def test_kept_libraries_are_bounded(fmu_path):
    from quadcosim.fmu import plant as plant_mod

    plants = [Plant(fmu=fmu_path, instance_name=f"p{i}") for i in range(plant_mod.MAX_IDLE + 2)]
    key = plant_mod._slave_key(plants[0]._slave)
    assert len({id(p._slave) for p in plants}) == len(plants)  # none shares an instance
    unloaded = []
    for p in plants:
        free = p._slave.freeLibrary
        p._slave.freeLibrary = lambda free=free: unloaded.append(1) or free()
        p.close()
    assert len(plant_mod._IDLE[key]) == plant_mod.MAX_IDLE
    assert len(unloaded) == 2
    for s in plant_mod._IDLE[key]:
        del s.freeLibrary  # the kept ones, back to the class's


def test_identity_is_read_again_when_the_file_changes(fmu_path, tmp_path):
    import os

    from quadcosim.fmu.plant import identity, unpacked

    md = tmp_path / "modelDescription.xml"
    text = (unpacked(fmu_path) / "modelDescription.xml").read_text(encoding="utf-8")
    md.write_text(text, encoding="utf-8")
    guid, model = identity(md)
    assert f'guid="{guid}"' in text and model == "Quadrotor"
    md.write_text(text.replace(guid, "{changed}"), encoding="utf-8")
    st = md.stat()
    os.utime(md, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # whatever the clock's grain
    assert identity(md) == ("{changed}", "Quadrotor")


def test_variable_communication_steps(fmu_path):
    """Steps of T, 2T and T/2 land where steps of T/2 do: RK4 at the same solver step."""
    wh = hover_speed()
    cmd = [wh + 5, wh - 3, wh + 2, wh - 1]
    with Plant({"z0": 5.0}, fmu=fmu_path) as a, Plant({"z0": 5.0}, fmu=fmu_path) as b:
        a.set_inputs(cmd)
        b.set_inputs(cmd)
        for n in range(1, 15):
            a.step_to(n * T / 2)
        for t in (T, 3 * T, 3.5 * T, 7 * T):
            b.step_to(t)
        assert b.get(STATE) == pytest.approx(a.get(STATE), abs=1e-12)


def test_rests_on_the_ground_takes_off_and_lands(fmu_path):
    wh = hover_speed()
    with Plant({"z0": 0.0, "tau_motor": 0.0}, fmu=fmu_path) as plant:
        assert plant.in_contact()
        plant.set_inputs([0.8 * wh] * 4)  # not enough thrust: stays put
        for n in range(1, 15):
            plant.step_to(n * T)
            assert plant.get(POSE) == [0.0] * 6
            assert plant.in_contact()
        plant.set_inputs([1.1 * wh] * 4)  # climbs
        for n in range(15, 43):
            plant.step_to(n * T)
        z, vz = plant.get(["z", "vz"])
        assert not plant.in_contact() and z > 0.1 and vz > 0
        plant.set_inputs([0.0] * 4)  # motors off: falls, lands, never below z = 0
        zs = []
        for n in range(43, 43 + 70):
            plant.step_to(n * T)
            zs.append(plant.get(["z"])[0])
        assert min(zs) >= 0.0
        assert plant.in_contact()
        assert plant.get(POSE + ["vz", "ax", "az"]) == [0.0] * 9


def test_ground_contact_in_model_exchange(fmu_path):
    """CVode with the FMU's event indicators: a dropped vehicle stops at z = 0."""
    res = simulate_fmu(str(fmu_path), fmi_type="ModelExchange", start_values={"z0": 2.0},
                       output=["z", "vz", "in_contact"], stop_time=2.0, output_interval=0.01)
    assert res["z"].min() >= -1e-6
    assert res["in_contact"][-1]
    t_fall = np.sqrt(2 * 2.0 / 9.81)
    first_contact = res["time"][np.argmax(res["in_contact"])]
    assert first_contact == pytest.approx(t_fall, abs=0.011)
