"""FMUs that the tests build: a plain PD hover controller written here with pythonfmu (a
controller the project did not make), and helpers to write scenarios that use FMUs."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

#: The plain PD controller: altitude PD to z_ref with gravity fed forward, and level
#: attitude (pitch and roll PD); it reads the plant's outputs by their names and writes
#: w1_cmd..w4_cmd. Motor thrusts f_i = k w_i^2 (5); pitch moment (f2 - f4) l, roll
#: (f3 - f1) l (docs/model.md). It also counts its steps in an Integer output.
PD_SOURCE = textwrap.dedent('''
    import math

    from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real


    class PdHover(Fmi2Slave):
        description = "A plain PD hover controller"

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.z_ref, self.kp, self.kd = 0.5, 6.0, 4.0
            self.kp_att, self.kd_att = 4.0, 3.0
            self.m, self.g, self.k, self.l, self.I = 0.52, 9.81, 2.98e-6, 0.205, 6.228e-3
            for n in ("z", "vz", "theta", "phi", "theta_dot", "phi_dot"):
                setattr(self, n, 0.0)
            w = math.sqrt(self.m * self.g / (4 * self.k))
            self.w1_cmd = self.w2_cmd = self.w3_cmd = self.w4_cmd = w
            self.steps = 0
            for n in ("z_ref", "kp", "kd", "kp_att", "kd_att", "m", "g", "k", "l", "I"):
                self.register_variable(Real(n, causality=Fmi2Causality.parameter,
                                            variability=Fmi2Variability.tunable))
            for n in ("z", "vz", "theta", "phi", "theta_dot", "phi_dot"):
                self.register_variable(Real(n, causality=Fmi2Causality.input))
            for n in ("w1_cmd", "w2_cmd", "w3_cmd", "w4_cmd"):
                self.register_variable(Real(n, causality=Fmi2Causality.output))
            self.register_variable(Integer("steps", causality=Fmi2Causality.output,
                                           variability=Fmi2Variability.discrete))

        def do_step(self, current_time, step_size):
            u = self.m * (self.g + self.kp * (self.z_ref - self.z) - self.kd * self.vz)
            d_theta = self.I * (-self.kp_att * self.theta - self.kd_att * self.theta_dot) / self.l
            d_phi = self.I * (-self.kp_att * self.phi - self.kd_att * self.phi_dot) / self.l
            f = (u / 4 - d_phi / 2, u / 4 + d_theta / 2, u / 4 + d_phi / 2, u / 4 - d_theta / 2)
            w = [math.sqrt(max(fi, 0.0) / self.k) for fi in f]
            self.w1_cmd, self.w2_cmd, self.w3_cmd, self.w4_cmd = w
            self.steps += 1
            return True
''')

PD_INPUTS = ("z", "vz", "theta", "phi", "theta_dot", "phi_dot")


def build_pd_fmu(folder: Path) -> Path:
    """Build PdHover.fmu in folder (pythonfmu's own builder)."""
    from pythonfmu.builder import FmuBuilder

    src = folder / "pd_hover.py"
    src.write_text(PD_SOURCE)
    try:
        return FmuBuilder.build_FMU(src, dest=folder / "PdHover.fmu")
    finally:
        if str(folder) in sys.path:
            sys.path.remove(str(folder))
        sys.modules.pop("pd_hover", None)


def connections_toml(pairs) -> str:
    return "".join(f'\n[[connections]]\nfrom = "{a}"\nto = "{b}"\n' for a, b in pairs)


#: The PD loop's wiring: the plant's outputs to the PD's inputs, its commands back.
PD_WIRING = [(f"plant.{v}", f"controller.{v}") for v in PD_INPUTS] + \
    [(f"controller.w{i}_cmd", f"plant.w{i}_cmd") for i in range(1, 5)]


# ---- hosting pythonfmu FMUs in child processes -----------------------------------------
# pythonfmu 0.7's runtime corrupts the hosting interpreter once several copies of it (FMUs
# unpacked to different folders) have been loaded and unloaded in one process: every test
# that steps a pythonfmu FMU does it in a child process, as a CLI run does.

def run_cli(*args, cwd=None, timeout=300):
    """`quadcosim ARGS` in a child process: (returncode, stdout, stderr)."""
    import subprocess

    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd)
    return proc.returncode, proc.stdout, proc.stderr


def in_child(function: str, *args, timeout=300):
    """fmus.FUNCTION(*args) in a child process; returns what it returns (JSON)."""
    import json
    import subprocess

    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"import fmus; print(json.dumps(fmus.{function}(*json.loads(sys.argv[1]))))")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps([str(a) if isinstance(
        a, Path) else a for a in args])], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


POSE = ("x", "y", "z", "psi", "theta", "phi")


def jacobi_with_fmpy(plant_fmu, ctl_fmu, plant_params, ctl_params, n, folder):
    """A fixed-step Jacobi master with fmpy alone: both units step from t_k = k/14 with the
    other's outputs of t_k; the controller's initial outputs feed the plant's first step.
    Returns the plant's pose at t_0 ... t_n."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    units = []
    for name, path, params in (("plant", plant_fmu, plant_params),
                               ("controller", ctl_fmu, ctl_params)):
        md = read_model_description(path, validate=False)
        vr = {v.name: v.valueReference for v in md.modelVariables}
        s = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, f"{folder}/{name}"),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.setReal([vr[k] for k in params], list(params.values()))
        s.exitInitializationMode()
        units.append((s, vr))
    (p, pv), (c, cv) = units
    cmds = [f"w{i}_cmd" for i in range(1, 5)]
    rows = []
    for k in range(n + 1):
        y = p.getReal([pv[v] for v in PD_INPUTS])
        u = c.getReal([cv[v] for v in cmds])
        rows.append(p.getReal([pv[v] for v in POSE]))
        if k == n:
            break
        c.setReal([cv[v] for v in PD_INPUTS], y)
        p.setReal([pv[v] for v in cmds], u)
        c.doStep(currentCommunicationPoint=k / 14, communicationStepSize=1 / 14)
        p.doStep(currentCommunicationPoint=k / 14, communicationStepSize=1 / 14)
    for s, _ in units:
        s.terminate()
        s.freeInstance()
    return rows


def fmpy_simulate_ssp(ssp, stop_time):
    """fmpy.ssp.simulation.simulate_ssp of an SSP, with the components' parameter bindings
    as the parameter set it applies (named component.variable): the plant's pose at the
    end of each step, as {name: [values]} with the time at each step's end."""
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import Parameter, ParameterSet, read_ssd

    ps = ParameterSet(name="all")
    for c in read_ssd(ssp).system.elements:
        for b in c.parameterBindings:
            for s in b.parameterValues:
                for p in s.parameters:
                    q = Parameter(name=f"{c.name}.{p.name}")
                    q.type, q.value = p.type, p.value
                    ps.parameters.append(q)
    T = 1 / 14
    r = simulate_ssp(ssp, stop_time=stop_time, step_size=T, parameter_set=ps)
    # a row holds the time at the start of a step and the values at its end
    out = {"time": [float(t + T) for t in r["time"]]}
    for v in POSE:
        out[v] = [float(x) for x in r[f"plant.{v}"]]
    return out


def libcosim_ssp(ssp, n):
    """libcosim runs an SSP for n steps of 71,428,571 ns: (ok, end time [ns], plant pose)."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    from quadcosim.fmu.plant import resolve

    log_output_level(CosimLogLevel.WARNING)
    ex = CosimExecution.from_ssp_file(ssp_path=ssp, step_size=71_428_571)
    plant = ex.slave_index_from_instance_name("plant")
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    ok = ex.step(n)
    return [ok, ex.status().current_time, obs.last_real_values(plant, resolve(list(POSE)))]


def run_ssp_twice(ssp):
    """The same SSP run twice in one process: both runs' final pose."""
    from quadcosim.cosim.ssp import run_ssp

    out = []
    for _ in range(2):
        result, _, data, _ = run_ssp(ssp, None, progress=False)
        assert result.status == "completed", result.reason
        out.append([data[v][-1] for v in POSE])
    return out
