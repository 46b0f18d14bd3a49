"""PO4AO trainings: the public controller for any loop, its state and checkpoints, and the runs on our bench.

* :mod:`.controller`: :class:`PO4AOController`, Algorithm 1 driven by any loop's frames.
* :mod:`.state`: the learner, the data set and the record carried from episode to episode.
* :mod:`.checkpoint`: the training on disk, bound to the loop it was trained on.
* :mod:`.bench`: ``po4ao train`` and ``po4ao evaluate`` on the simulated bench (with the replayed baseline).
* :mod:`.summary`: the run folder's ``summary.json`` and files.
"""

from .checkpoint import SavedTraining, read_training, resume_state, write_checkpoint
from .controller import PO4AOController, deployed_supervisor
from .state import TrainingLog, TrainingState, Verified

__all__ = ["PO4AOController", "SavedTraining", "TrainingLog", "TrainingState", "Verified", "deployed_supervisor",
           "read_training", "resume_state", "write_checkpoint"]
