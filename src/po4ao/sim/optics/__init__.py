"""The physical bench. This package is the only one that imports hcipy."""

from po4ao.sim.optics.atmosphere import Atmosphere, von_karman_phase_covariance, von_karman_structure_function
from po4ao.sim.optics.bench import Bench
from po4ao.sim.optics.dm import DeformableMirror, LeastSquaresFit, active_actuators, actuator_grid_positions
from po4ao.sim.optics.pupil import Pupil, make_pupil
from po4ao.sim.optics.science import ScienceCamera, ScienceFrame
from po4ao.sim.optics.wfs import IdealSensor, PyramidSensor, WavefrontSensor, make_sensor, valid_subapertures

__all__ = [
    "Atmosphere", "Bench", "DeformableMirror", "IdealSensor", "LeastSquaresFit", "Pupil", "PyramidSensor",
    "ScienceCamera", "ScienceFrame", "WavefrontSensor", "active_actuators", "actuator_grid_positions", "make_pupil",
    "make_sensor",
    "valid_subapertures", "von_karman_phase_covariance", "von_karman_structure_function",
]
