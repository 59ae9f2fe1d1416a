"""The MAVLink bridge: the co-simulated vehicle as a MAVLink vehicle."""
