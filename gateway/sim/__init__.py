"""Compositions of the gateway with the emulated hardware: the demo and the experiment.

The only part of `gateway` that imports `sim_devices`; nothing in the product path does.
"""
