"""The operators: numpy-only models of who drives the instruments.

- :mod:`lapsim.operators.subjects`: human-like synthetic subjects (tempo, warps, tremor, misses)
  that the task oracles are performed with (:class:`Operator`, :class:`SubjectProfile`, ``SUBJECTS``);
- :mod:`lapsim.operators.master`: the operator side of the console (trainer handles, a da Vinci
  master with motion scaling and clutching).

A leaf of the architecture: it imports nothing of the simulator, so tasks, the recorder and the
environments all use it.
"""

from lapsim.operators.master import MasterConsole, TrainerHandles
from lapsim.operators.subjects import SUBJECTS, Operator, SubjectProfile, subject

__all__ = ["SUBJECTS", "MasterConsole", "Operator", "SubjectProfile", "TrainerHandles", "subject"]
