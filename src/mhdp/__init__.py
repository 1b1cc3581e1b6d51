"""mhdp: active perception on top of the Multimodal Hierarchical Dirichlet Process.

Main entry points:

* :class:`MHDP` — the model (fit, recognize, save/load);
* :func:`load_dataset` — read the generic or the authors' data layout;
* :class:`ActivePerception` — information gain of actions on a fitted model;
* :func:`information_gain`, :func:`exact_information_gain` — the estimator itself;
* :mod:`mhdp.selection` — greedy, lazy greedy, random and brute-force optimizers.
"""

from ._version import __version__

from .active import ActivePerception, AdaptiveMC, evaluate, plan  # noqa: E402
from .datasets import synthetic  # noqa: E402
from .errors import DataError, InputError, ModelFileError  # noqa: E402
from .infogain import IGEstimate, exact_information_gain, information_gain  # noqa: E402
from .data import Dataset, load_dataset  # noqa: E402
from .model import MHDP, Recognition  # noqa: E402

__all__ = [
    "MHDP",
    "Recognition",
    "Dataset",
    "load_dataset",
    "synthetic",
    "ActivePerception",
    "AdaptiveMC",
    "evaluate",
    "plan",
    "information_gain",
    "exact_information_gain",
    "IGEstimate",
    "DataError",
    "InputError",
    "ModelFileError",
    "__version__",
]
