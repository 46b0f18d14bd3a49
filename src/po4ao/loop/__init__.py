"""The loop model and the loop protocol: what a controller knows of an AO loop, and how it drives one.

numpy only, the lowest layer of the package: a user's loop, our simulated bench and every controller meet here.
"""

from po4ao.loop.command import CommandStage
from po4ao.loop.grid import ActuatorGrid, GridError
from po4ao.loop.model import LoopModel, LoopModelError
from po4ao.loop.projection import ProjectionFactors
from po4ao.loop.protocol import AOLoop, Diagnostics, Modulation

__all__ = ["AOLoop", "ActuatorGrid", "CommandStage", "Diagnostics", "GridError", "LoopModel", "LoopModelError",
           "Modulation", "ProjectionFactors"]
