"""Controllers: one small interface (:class:`Controller`) for the integrator, the reference and PO4AO."""

from .base import BenchDriver, Controller
from .eof import EOFController
from .ideal import InstantaneousReference
from .integrator import Integrator
from .modal_integrator import ModalIntegrator

__all__ = ["BenchDriver", "Controller", "EOFController", "InstantaneousReference", "Integrator", "ModalIntegrator"]
