"""How histograms become the model's features: one fitted, saved step before the sampler.

The MHDP weighs every feature alike and takes an object's features as
independent draws from its category. Real histograms are neither: one
modality may have 10^4 features per object beside one with 10, and the
histograms of one category vary far more than multinomial noise. What the
model is fed is therefore a choice of its own, made once when the model is
fitted and applied the same way to every new object. ``docs/representation.md``
gives the reasoning and the measurements; this module gives the choice one
name, :class:`Representation`, with three presets:

``"auto"`` (the default)
    Balance the modalities (``balance="adaptive"``) and give every quantile-
    binned variable a categorical of its own (``variables="auto"``).
``"dispersion"``
    The same with ``balance="dispersion"``: only lopsided modalities are
    scaled, so categories stay finer where the sizes are comparable.
``"paper"``
    The paper's model: one categorical per modality, nothing balanced; the
    histograms are resampled at random to N^m where ``resample`` (or the
    data's ``modalities.toml``) sets it, as in Experiment 1.

A fitted model holds the outcome (``MHDP.representation_``, a
:class:`FittedRepresentation`): the total each modality is rounded to, the
paper's resample counts, the variables of each modality and the features a
virtual observation has. It is written to the model file and applied to new
objects by :meth:`FittedRepresentation.transform`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping

import numpy as np

from ._balance import balance_targets, dispersion_targets, one_per_variable, round_to_total
from ._validation import check_int, check_known_modalities, check_random_state, is_int, per_modality
from .data import resample_counts
from .errors import InputError

__all__ = ["Representation", "FittedRepresentation", "PRESETS", "BALANCE_RULES", "resolve_representation"]

#: The named balance rules (the default first). ``"adaptive"`` is ``"dispersion"`` when the modalities' sizes
#: differ tenfold or more, else every modality scaled to its worth with a floor at the median worth.
BALANCE_RULES = ("adaptive", "dispersion")
#: Largest total a ``balance`` dict or a ``resample`` count may ask for.
MAX_TOTAL = 10**7


@dataclasses.dataclass(frozen=True)
class Representation:
    """The data representation a :class:`~mhdp.model.MHDP` is fitted on.

    Parameters
    ----------
    balance : {"adaptive", "dispersion"}, dict or None, default="adaptive"
        Scale histograms *down* (deterministic largest-remainder rounding) so
        that no modality outweighs the others and no histogram counts for more
        than its features are worth. ``"adaptive"``: when the modalities' mean
        sizes differ tenfold or more, those above the median size are scaled
        down, but only as far as their spread around a pilot fit's categories
        says their features are worth; otherwise every modality is scaled to
        its worth, floored at the median of the modalities' worths.
        ``"dispersion"``: the first branch only (nothing is scaled when the
        sizes are comparable). A dict modality -> total caps those modalities
        by hand. None: the counts as they are.
    variables : "auto", None, int or dict, default="auto"
        Modalities made of V variables of b bins each, one feature per
        variable (continuous measurements put in quantile bins): each variable
        gets a categorical of its own. ``"auto"``: the data's
        ``modalities.toml`` ``variables`` where set, else V when the training
        histograms have that shape (never the case for bag-of-features
        histograms). None: one categorical per modality (the paper's model).
        An int or a dict modality -> V sets it (a dict leaves the others to
        ``"auto"``). Such modalities are never balanced or resampled.
    resample : int, dict or None, default=None
        The paper's random resampling: modality -> N^m, every histogram drawn
        again as N^m features from its own proportions, in training and for
        new objects (Experiment 1: v=100, as=80, ah=130, h=30). Modalities it
        does not set take the data's ``modalities.toml`` ``resample``. Such
        modalities are not balanced.
    """

    balance: object = "adaptive"
    variables: object = "auto"
    resample: object = None

    def __post_init__(self):
        b = self.balance
        if not (b is None or (isinstance(b, str) and b in BALANCE_RULES) or isinstance(b, Mapping)):
            raise InputError(f"balance must be one of {', '.join(map(repr, BALANCE_RULES))}, None or a per-modality "
                             f"dict of totals, got {b!r}")
        v = self.variables
        if not (v is None or v == "auto" or is_int(v) or isinstance(v, Mapping)):
            raise InputError(f"variables must be 'auto', None, a number of variables or a per-modality dict, got {v!r}")
        r = self.resample
        if not (r is None or is_int(r) or isinstance(r, Mapping)):
            raise InputError(f"resample must be None, a number of features or a per-modality dict, got {r!r}")

    def to_json(self):
        """The preset's name, or the three settings as JSON values."""
        for name, preset in PRESETS.items():
            if self == preset:
                return name
        return {"balance": _plain(self.balance), "variables": _plain(self.variables), "resample": _plain(self.resample)}

    @classmethod
    def from_json(cls, value) -> "Representation":
        """Inverse of :meth:`to_json` (raises InputError)."""
        if isinstance(value, dict):
            if set(value) != {"balance", "variables", "resample"}:
                raise InputError("a representation must name balance, variables and resample")
            return cls(**value)
        if not isinstance(value, str):
            raise InputError(f"a representation must be a preset's name or an object, got {value!r}")
        return resolve_representation(value)

    # ------------------------------------------------------------- fitting
    def fit(self, dataset, resample_rng, pilot: Callable) -> tuple:
        """Fit the representation on a dataset; returns ``(FittedRepresentation, counts, pilot_run)``.

        ``resample_rng`` draws the paper's resampling; ``pilot(counts, target, variables, copy_stream)`` runs a pilot fit
        of the model on ``counts`` scaled down to ``target`` (modality -> total) and returns ``(assign, run)``:
        the training argmax and the run, which the caller may resume when it scaled nothing. ``counts`` is what
        the sampler is fed.
        """
        mods = list(dataset.modalities)
        settings = dataset.settings or {}
        resample = per_modality("resample", self.resample, mods, settings, "resample", check=_total)
        variables = self._variables(dataset, resample)
        counts = {m: dataset.counts[m] for m in mods}
        if any(v is not None for v in resample.values()):
            counts = {m: (resample_counts(counts[m], resample[m], resample_rng) if resample[m] is not None
                          else counts[m]) for m in mods}
        balance, rule, run = self._balance(counts, resample, variables, pilot)
        counts = {m: round_to_total(counts[m], balance[m], up=False) if balance[m] is not None else counts[m]
                  for m in mods}
        features = {}
        for m in mods:
            t = counts[m].sum(axis=1)
            t = t[t > 0]
            features[m] = (min(int(np.median(t)) if t.size else 0, balance[m]) if balance[m] is not None else None)
        fitted = FittedRepresentation(resample=resample, balance=balance, variables=variables, features=features,
                                      rule=rule)
        return fitted, counts, run

    def _variables(self, dataset, resample) -> dict:
        mods = dataset.modalities
        settings = dataset.settings or {}
        value = self.variables
        check_known_modalities("variables", value, mods)
        out = {}
        for m in mods:
            d = int(dataset.counts[m].shape[1])
            v = value.get(m, "auto") if isinstance(value, Mapping) else value
            if v == "auto":
                v = (settings.get(m) or {}).get("variables")
                if v is None:
                    out[m] = None if resample[m] is not None else one_per_variable(dataset.counts[m])
                    continue
            if v is None:
                out[m] = None
                continue
            v = check_int(f"variables[{m!r}]", v, minimum=1, maximum=d)
            if d % v:
                raise InputError(f"modality {m!r}: {v} variables do not divide its {d} bins into equal blocks")
            if v > 1 and resample[m] is not None:
                raise InputError(f"modality {m!r} has {v} variables and cannot be resampled (resampling would break "
                                 "its one feature per variable): drop its resample setting or set variables to 1")
            out[m] = v if v > 1 else None
        return out

    def _balance(self, counts, resample, variables, pilot) -> tuple:
        """(modality -> total or None, the rule applied or None, the pilot run to resume or None)."""
        mods = list(counts)
        b = self.balance
        rule = run = None
        sized = {m: counts[m] for m in mods if resample[m] is None}
        # modalities of several variables count towards the median size but are never scaled (one feature each)
        free = {m: c for m, c in sized.items() if not variables.get(m)}
        if b is None:
            target = {}
        elif isinstance(b, str):
            target = {m: t for m, t in balance_targets(sized).items() if m in free}
            rule = "dispersion" if (b == "dispersion" or target) else "worth-median"
            if (rule == "dispersion" and target) or (rule == "worth-median" and free):
                # "worth-median" pilots the fit's own counts from a copy of the fit's stream: when it scales
                # nothing, the fit is the pilot continued, bit for bit the fit of the unscaled counts
                worth = rule == "worth-median"
                assign, pilot_run = pilot(counts, target, variables, worth)
                run = pilot_run if worth else None
                target = dispersion_targets(free, assign, target, every=worth, median_floor=worth)
        else:
            check_known_modalities("balance", b, mods)
            target = {m: check_int(f"balance[{m!r}]", v, minimum=1, maximum=MAX_TOTAL) for m, v in b.items()
                      if v is not None}
            fixed = sorted(m for m in target if variables.get(m))
            if fixed:
                raise InputError(f"balance names modality {fixed[0]!r}, which has {variables[fixed[0]]} variables "
                                 "(one feature each) and cannot be scaled")
        balance = {m: (int(target[m]) if m in target and m in free else None) for m in mods}
        if any(v is not None for v in balance.values()):
            run = None
        return balance, rule, run


#: The named representations.
PRESETS = {
    "auto": Representation(),
    "dispersion": Representation(balance="dispersion"),
    "paper": Representation(balance=None, variables=None),
}


def resolve_representation(value) -> Representation:
    """``MHDP(representation=...)``: a preset's name or a :class:`Representation` (raises InputError)."""
    if isinstance(value, Representation):
        return value
    if isinstance(value, str) and value in PRESETS:
        return PRESETS[value]
    raise InputError(f"representation must be one of {', '.join(map(repr, PRESETS))} or a Representation, "
                     f"got {value!r}")


@dataclasses.dataclass(frozen=True)
class FittedRepresentation:
    """A :class:`Representation` fitted on training data (``MHDP.representation_``).

    Attributes
    ----------
    resample : dict
        Modality -> N^m the histograms are resampled to at random, or None.
    balance : dict
        Modality -> the total its histograms are rounded down to, or None.
    variables : dict
        Modality -> its number of variables V (each a categorical of its own), or None.
    features : dict
        Modality -> the features of a balanced modality's virtual observation (the training median, capped by
        the total), or None.
    rule : str or None
        The named balance rule applied (``"adaptive"`` resolved to ``"dispersion"`` or ``"worth-median"``).
    """

    resample: dict
    balance: dict
    variables: dict
    features: dict
    rule: str | None = None

    def transform(self, observation: Mapping, random_state=None, resample: bool = True) -> dict:
        """A new object's (validated) counts as the model sees them: resampled where the model resamples
        (``resample=False`` skips that, for counts resampled once already), rounded down where it balances."""
        rng = check_random_state(random_state)
        obs = dict(observation)
        if resample:
            obs = {m: (resample_counts(c, self.resample[m], rng) if self.resample.get(m) is not None and c.sum() > 0
                       else c) for m, c in obs.items()}
        return {m: (round_to_total(c, self.balance[m], up=False) if self.balance.get(m) is not None else c)
                for m, c in obs.items()}

    def describe(self) -> str:
        """One line: what the representation scales (empty when it changes nothing)."""
        parts = []
        if any(v is not None for v in self.resample.values()):
            parts.append("resampled to " + ", ".join(f"{m}={n}" for m, n in self.resample.items() if n is not None))
        if any(v is not None for v in self.balance.values()):
            parts.append(f"balance {self.rule or 'by hand'}: histograms scaled down to at most "
                         + ", ".join(f"{n} ({m})" for m, n in self.balance.items() if n is not None))
        if any(self.variables.values()):
            parts.append("one categorical per variable: "
                         + ", ".join(f"{m} ({v})" for m, v in self.variables.items() if v))
        return "; ".join(parts)


def _plain(v):
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if is_int(v):
        return int(v)
    return v


def _total(label, v):
    """A resample count N^m: None or an integer from 1 to :data:`MAX_TOTAL`."""
    return None if v is None else check_int(label, v, minimum=1, maximum=MAX_TOTAL)

