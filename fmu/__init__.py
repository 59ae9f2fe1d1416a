"""The plant: the four-rotor rotorcraft of the paper as an FMI 2.0 FMU (``Quadrotor``).

>>> from quadcosim.fmu import build_fmu
>>> path = build_fmu()            # built on first use, then cached  # doctest: +SKIP
"""

from .build import BuildError, build_fmu, cache_dir, model_description, source_hash
from .variables import BOOLEANS, REALS, STATES, T_PAPER, value_references

__all__ = ["BOOLEANS", "BuildError", "REALS", "STATES", "T_PAPER", "build_fmu", "cache_dir",
           "model_description", "source_hash", "value_references"]
