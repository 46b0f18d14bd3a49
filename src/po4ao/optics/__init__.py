"""The physical bench. This package is the only one that imports hcipy."""

from .atmosphere import Atmosphere, von_karman_phase_covariance, von_karman_structure_function
from .bench import Bench
from .dm import DeformableMirror, LeastSquaresFit, active_actuators, actuator_grid_positions
from .pupil import Pupil, make_pupil
from .science import ScienceCamera, ScienceFrame
from .wfs import IdealSensor, PyramidSensor, WavefrontSensor, make_sensor, valid_subapertures

__all__ = [
    "Atmosphere", "Bench", "DeformableMirror", "IdealSensor", "LeastSquaresFit", "Pupil", "PyramidSensor",
    "ScienceCamera", "ScienceFrame", "WavefrontSensor", "active_actuators", "actuator_grid_positions", "make_pupil",
    "make_sensor",
    "valid_subapertures", "von_karman_phase_covariance", "von_karman_structure_function",
]
