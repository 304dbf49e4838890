"""Simulated vehicle ECU: firmware-style C (core, HAL backends, plant) plus its Python build and CLI."""
