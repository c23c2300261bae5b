"""Simulated drivers: the ARCS controller (a real TCP server), the greenhouse and the D415."""
