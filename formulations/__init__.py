"""Solving methods, one module each, registered by name (`formulations.base.register`).

Importing this package registers every built-in method; `REGISTRY` maps
names to classes and `get_method(name)` returns an instance.
"""

from .base import REGISTRY, Formulation, Problem, get_method, register  # noqa: F401
from . import anyplan, bnb, external, gcs, gdp, layered, milp, sts, transcription  # noqa: F401,E402  (registering imports)

__all__ = ["REGISTRY", "Formulation", "Problem", "get_method", "register"]
