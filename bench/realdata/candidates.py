"""The candidate settings measured by bench_realdata.py (see docs/benchmarks.md).

Candidates of rules the library has since dropped (the median rule ``balance="auto"``, ``"worth"``, ``alpha0="ml"``
on the library's fit) are gone; their figures stay in docs/benchmarks.md.
"""
from mhdp.representation import Representation

from .harness import Candidate

CANDIDATES = {c.name: c for c in [
    Candidate("defaults", defaults=True),
    # the defaults before MHDP(variables="auto"): one categorical per modality, quantile-binned views included
    Candidate("defaults-novars", defaults=True, lib={"representation": Representation(variables=None)}),
    # round 7: likelihood temperatures per modality by the training labels' leave-one-out score (MHDP.temper("labels"))
    Candidate("defaults-temper", defaults=True, lib={"temper": "labels"}),
    # the paper's hyperparameters with random resampling to 200 features where a modality has more
    Candidate("paper", balance="resample", rule="cap200", paper_authors=True),
    Candidate("resample100", balance="resample", rule="cap100"),
    Candidate("det200", balance="det", rule="cap200"),
    Candidate("det100", balance="det", rule="cap100"),
    Candidate("det50", balance="det", rule="cap50"),
    Candidate("detsqrt", balance="det", rule="sqrt"),
    Candidate("weight200", balance="weight", rule="cap200"),
    Candidate("weight100", balance="weight", rule="cap100"),
    Candidate("det100-hyper", balance="det", rule="cap100", hyper=True),
    Candidate("det100-ml", balance="det", rule="cap100", alpha0="ml"),
    Candidate("det100-ml-hyper", balance="det", rule="cap100", alpha0="ml", hyper=True),
    Candidate("det100-a1", balance="det", rule="cap100", alpha0=1.0),
    Candidate("det100-a05", balance="det", rule="cap100", alpha0=0.5),
    Candidate("det100-l1", balance="det", rule="cap100", lam=1.0),
    Candidate("det100-3ch", balance="det", rule="cap100", chains=3),
    Candidate("det100-ml-3ch", balance="det", rule="cap100", alpha0="ml", chains=3),
    Candidate("det200-ml", balance="det", rule="cap200", alpha0="ml"),
    Candidate("detsqrt-ml", balance="det", rule="sqrt", alpha0="ml"),
]}

# equal total per modality (deterministic largest-remainder rounding of each histogram to 100 features)
for _c in [
    Candidate("eq100", balance="det", rule="eq100"),
    Candidate("eq100-ml", balance="det", rule="eq100", alpha0="ml"),
    Candidate("eq100-ml-g5", balance="det", rule="eq100", alpha0="ml", gamma=5.0),
    Candidate("eq100-ml-hyper", balance="det", rule="eq100", alpha0="ml", hyper=True),
    Candidate("eq100-ml-3ch", balance="det", rule="eq100", alpha0="ml", chains=3),
    Candidate("eq100-ml-g5-3ch", balance="det", rule="eq100", alpha0="ml", gamma=5.0, chains=3),
    Candidate("eq100-ml-hyper-3ch", balance="det", rule="eq100", alpha0="ml", hyper=True, chains=3),
    Candidate("weq100-ml", balance="weight", rule="eq100", alpha0="ml"),
]:
    CANDIDATES[_c.name] = _c

# downsampling only (N^m = 100 where a modality has more), same hyperparameter choices: better calibrated, coarser
for _c in [
    Candidate("det100-ml-g5", balance="det", rule="cap100", alpha0="ml", gamma=5.0),
    Candidate("det100-ml-g5-3ch", balance="det", rule="cap100", alpha0="ml", gamma=5.0, chains=3),
]:
    CANDIDATES[_c.name] = _c

# fit with equal totals (eq100), recognise and compute IG with downsampling only (cap100): the small modalities
# are not inflated at recognition, so the posterior from a weak view is not overconfident
for _c in [
    Candidate("eq100-ml-g5-3ch-r", balance="det", rule="eq100", alpha0="ml", gamma=5.0, chains=3, recog_rule="cap100"),
]:
    CANDIDATES[_c.name] = _c

# the same, with calibrated information gain (effective feature counts from the categories' overdispersion)
for _c in [
    Candidate("paper-cal", balance="resample", rule="cap200", paper_authors=True, calibrate=True),
    Candidate("eq100-ml-g5-3ch-r-cal", balance="det", rule="eq100", alpha0="ml", gamma=5.0, chains=3, recog_rule="cap100",
              calibrate=True),
]:
    CANDIDATES[_c.name] = _c

# calibrated IG with the library's defaults: since calibrate=None follows the library (True), the same as "defaults"
for _c in [Candidate("defaults-cal", defaults=True, calibrate=True)]:
    CANDIDATES[_c.name] = _c

# the library's own balancing options, with split-merge moves (MHDP(split_merge=n))
for _c in [
    Candidate("disp-sm", defaults=True, lib=dict(representation="dispersion", split_merge=20)),
    Candidate("disp-sm10", defaults=True, lib=dict(representation="dispersion", split_merge=10)),
]:
    CANDIDATES[_c.name] = _c

# information gain about the label instead of the category (ActivePerception(target="labels"))
for _c in [
    Candidate("defaults-labels", defaults=True, target="labels"),
    Candidate("paper-labels", balance="resample", rule="cap200", paper_authors=True, target="labels"),
    # the label table's smoothing before leave-one-out became the default: one pseudo-object per category
    Candidate("defaults-labels-s1", defaults=True, target="labels", label_smoothing=1.0),
]:
    CANDIDATES[_c.name] = _c
