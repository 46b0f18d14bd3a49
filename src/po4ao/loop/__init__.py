"""The loop model and the loop protocol: what a controller knows of an AO loop, and how it drives one.

numpy only, the lowest layer of the package: a user's loop, our simulated bench and every controller meet here.
"""

from .command import CommandStage
from .grid import ActuatorGrid, GridError
from .model import LoopModel, LoopModelError
from .projection import ProjectionFactors
from .protocol import AOLoop, Diagnostics, Modulation

__all__ = ["AOLoop", "ActuatorGrid", "CommandStage", "Diagnostics", "GridError", "LoopModel", "LoopModelError",
           "Modulation", "ProjectionFactors"]
