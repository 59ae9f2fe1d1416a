"""The co-simulation: controller unit, master and scenarios."""
