"""Controller laws on the actuator grid's image: one small interface (:class:`Controller`) for the integrator, the
modal integrator, the EOF predictor, the reference and PO4AO. They need the loop model only, never a simulator."""

from .base import Controller
from .eof import EOFLaw
from .ideal import InstantaneousReference
from .integrator import Integrator
from .modal_integrator import ModalIntegrator

__all__ = ["Controller", "EOFLaw", "InstantaneousReference", "Integrator", "ModalIntegrator"]
