"""Controllers: one small interface (:class:`Controller`) for the integrator, the reference and PO4AO."""

from .base import BenchDriver, Controller
from .ideal import InstantaneousReference
from .integrator import Integrator

__all__ = ["BenchDriver", "Controller", "InstantaneousReference", "Integrator"]
