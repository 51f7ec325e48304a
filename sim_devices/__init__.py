"""Emulated hardware speaking the real bytes: robot controller, readheads, adapters, CAN hub."""
