"""mhdp: active perception on top of the Multimodal Hierarchical Dirichlet Process.

Main entry points:

* :class:`MHDP` — the model (fit, recognize, save/load);
* :func:`load_dataset` — read the generic or the authors' data layout;
* :class:`Session` — the robot's ask/tell loop: suggest the next action, observe it;
* :class:`ActivePerception` — information gain of actions and decisions on one fitted model or an ensemble
  (:class:`RecognitionSettings`: how it recognises);
* :func:`evaluate` — the paper's simulated protocol on a labelled test set;
* :func:`information_gain`, :func:`exact_information_gain` — the estimator itself;
* :mod:`mhdp.selection` — greedy, lazy greedy, random and brute-force optimizers.

The layout runs one way: data (:mod:`mhdp.data`) → model (:mod:`mhdp.model`) →
information gain (:mod:`mhdp.infogain`) → objectives (:mod:`mhdp.objectives`) →
optimizers (:mod:`mhdp.selection`) → active perception (:mod:`mhdp.active`,
:mod:`mhdp.session`) → protocol (:mod:`mhdp.protocol`) → experiments
(:mod:`mhdp.experiments`) → command line (:mod:`mhdp.cli`).

Names are imported on first use, so ``import mhdp`` loads no compiled kernel.
"""

from importlib import import_module

from ._version import __version__
from .errors import DataError, InputError, ModelFileError

_EXPORTS = {
    "MHDP": "model",
    "Recognition": "model",
    "Dataset": "data",
    "load_dataset": "data",
    "synthetic": "datasets",
    "ActivePerception": "active",
    "RecognitionSettings": "active",
    "AdaptiveMC": "decision",
    "plan": "session",
    "Session": "session",
    "StopRule": "selection",
    "Suggestion": "session",
    "evaluate": "protocol",
    "EvaluationResult": "protocol",
    "information_gain": "infogain",
    "exact_information_gain": "infogain",
    "IGEstimate": "infogain",
}

__all__ = sorted(_EXPORTS) + ["DataError", "InputError", "ModelFileError", "__version__"]


def __getattr__(name):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'mhdp' has no attribute {name!r}")
    value = getattr(import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
