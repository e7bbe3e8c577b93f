"""bcmdp: block contextual MDPs on Meta-World, with task metadata.

``import bcmdp`` registers every environment id with Gymnasium. It imports neither MuJoCo nor torch:
the simulator is loaded only when an environment is built.
"""

from bcmdp import registration as _registration
from bcmdp.experiments import EXPERIMENTS, get_experiment
from bcmdp.registration import all_ids, resolve_id, suite_of
from bcmdp.suites import SUITES, get_suite
from bcmdp.tasks import TaskSpec, get_task

__version__ = "0.1.0"

_registration.register_all()

__all__ = [
    "EXPERIMENTS",
    "SUITES",
    "TaskSpec",
    "__version__",
    "all_ids",
    "get_experiment",
    "get_suite",
    "get_task",
    "resolve_id",
    "suite_of",
]
