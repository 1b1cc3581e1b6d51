"""Reading raw feature tables (``mhdp bof``): the vectorised reader against the row-by-row checked one, same run.

    PYTHONPATH=src python bench/bench_bof_read.py [--rows 100000] [--dim 32] [--repeats 5]

Writes a clean comma-separated table of ``--rows`` feature vectors (100 objects) to a temporary folder, then times
:func:`mhdp.rawdata.read_feature_table` (which takes the vectorised path on such a file) and the checked row-by-row
reader it falls back to on anything unusual (``mhdp.rawdata._feature_rows_checked``, the only path before). Both give
the same ids, rows and values (checked here, and by a property test in tests/test_bof_cli.py). Medians of
``--repeats``; the ratio is checked / vectorised.
"""
import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from mhdp._textio import _read_text
from mhdp.rawdata import _feature_rows_checked, read_feature_table


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", type=int, default=100_000)
    p.add_argument("--dim", type=int, default=32)
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args(argv)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "v.csv"
        X = rng.normal(size=(a.rows, a.dim))
        with open(path, "w") as fh:
            for i, x in enumerate(X):
                fh.write(f"obj{i * 100 // a.rows}," + ",".join(f"{v:.5f}" for v in x) + "\n")
        fast, slow = [], []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            r_fast = read_feature_table(path, "v")
            fast.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r_slow = _feature_rows_checked(_read_text(path, "v"), path, "v")
            slow.append(time.perf_counter() - t0)
        same = r_fast[0] == r_slow[0] and r_fast[1] == r_slow[1] and np.array_equal(r_fast[2], r_slow[2])
    mf, ms = statistics.median(fast), statistics.median(slow)
    print(f"{a.rows} rows x {a.dim} values: read_feature_table {mf:.3f} s, checked row by row {ms:.3f} s, "
          f"ratio {ms / mf:.1f}x; same result: {same}")


if __name__ == "__main__":
    main()
