"""Recording demonstrations: the generic recorder (``record_set``) and the CSV importer (``import_csv``).

The demonstration format itself (typed objects, saving, loading, validation) lives in
:mod:`lapsim.demos`, which imports no MuJoCo. Nothing here imports the simulator either: the tasks and
the synthetic operators hand the recorder a *producer* ``producer(index, seed) -> Demonstration``.
"""

from lapsim.record.importer import angular_velocity, expand_inputs, import_csv
from lapsim.record.recorder import RecordSummary, demo_filename, demo_seed, record_set

__all__ = [
    "RecordSummary",
    "angular_velocity",
    "demo_filename",
    "demo_seed",
    "expand_inputs",
    "import_csv",
    "record_set",
]
