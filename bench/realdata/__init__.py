"""Labelled real-data benchmarks for mhdp (issue 8) and the harness that scores them.

Builders (:mod:`.builders`) return :class:`Benchmark` objects holding mhdp.data.Dataset
train / test splits; the harness (:mod:`.harness`) fits candidate settings, scores the
categories against the labels, runs the active-perception loop and the IG calibration.
Needs the optional packages ``mvlearn`` (data files only; it is never imported) and
``tomotopy`` (peer model).
"""
from .builders import Benchmark, authors, cancer, digits, mfeat, BUILDERS  # noqa: F401
