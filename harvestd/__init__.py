"""harvestd: the software of a tomato-truss harvesting robot."""

__version__ = "0.1.0"
