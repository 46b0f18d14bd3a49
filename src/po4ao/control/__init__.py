"""Controller laws on the actuator grid's image: one small interface (:class:`Controller`) for the integrator, the
modal integrator, the EOF predictor, the reference and PO4AO. They need the loop model only, never a simulator."""

from po4ao.control.base import Controller
from po4ao.control.eof import EOFLaw
from po4ao.control.ideal import InstantaneousReference
from po4ao.control.integrator import Integrator
from po4ao.control.modal_integrator import ModalIntegrator

__all__ = ["Controller", "EOFLaw", "InstantaneousReference", "Integrator", "ModalIntegrator"]
