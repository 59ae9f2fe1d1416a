"""quadcosim: FMI co-simulation of a four-rotor rotorcraft with a nested-saturation controller."""

__version__ = "0.1.0"
