from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data" / "active-perception-mhdp"


@pytest.fixture(scope="session")
def real_data_dir():
    """The authors' Experiment 1 data, read in place from ../shared (never copied)."""
    if not (SHARED_DATA / "training").is_dir():
        pytest.skip(f"the authors' Experiment 1 data is not at {SHARED_DATA} (see README: where it is published)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def synthetic_small():
    from mhdp.datasets import synthetic

    return synthetic(random_state=0)


@pytest.fixture(scope="session")
def fitted_synthetic(synthetic_small):
    from mhdp.model import MHDP

    return MHDP(n_iter=150, random_state=1).fit(synthetic_small)


@pytest.fixture(scope="session")
def fitted_real(real_data_dir):
    from mhdp.data import PAPER_RESAMPLE, load_dataset
    from mhdp.model import MHDP
    from mhdp.representation import Representation

    tr = load_dataset(real_data_dir)
    return MHDP(n_iter=200, random_state=0, representation=Representation(resample=PAPER_RESAMPLE)).fit(tr)


@pytest.fixture(scope="session")
def small_data():
    """A small synthetic problem (the Experiment 2 recipe, 5 modalities): fast to fit, 4 actions after m1."""
    from mhdp.datasets import synthetic

    return synthetic(n_modalities=5, n_bins=8, n_features=30, random_state=3)


@pytest.fixture(scope="session")
def small_model(small_data):
    from mhdp.model import MHDP

    # the settings the downstream tests were written on (Gibbs moves only; the default fit is tested on its own)
    return MHDP(n_iter=100, random_state=0, split_merge=0).fit(small_data)


def write_generic(folder, ds, modalities=None, labels=True):
    """Write ``ds`` as a generic-layout folder (one <modality>.csv per modality, labels.csv)."""
    import numpy as np

    folder.mkdir(parents=True, exist_ok=True)
    for m in modalities or ds.modalities:
        np.savetxt(folder / f"{m}.csv", ds.counts[m], fmt="%d", delimiter=",")
    if labels and ds.labels is not None:
        np.savetxt(folder / "labels.csv", ds.labels, fmt="%d")
    return folder


def read_model_file(path):
    """(metadata, arrays) of a model file, read as plain numpy (for tests that craft model files)."""
    import json

    import numpy as np

    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    return json.loads(str(data.pop("meta"))), data


def write_model_file(path, meta, data, raw_meta=None):
    """Write a crafted model file: ``meta`` as JSON (or ``raw_meta`` as given) beside the arrays ``data``."""
    import json

    import numpy as np

    np.savez(path, meta=np.array(raw_meta if raw_meta is not None else json.dumps(meta)), **data)
    return path


def patch_declared_size(blob, member, size):
    """Set the uncompressed size a zip's central directory declares for ``member`` (crafted archives)."""
    name = member.encode()
    out = bytearray(blob)
    pos = out.find(b"PK\x01\x02")
    while pos >= 0:
        n = int.from_bytes(out[pos + 28 : pos + 30], "little")
        if bytes(out[pos + 46 : pos + 46 + n]) == name:
            out[pos + 24 : pos + 28] = size.to_bytes(4, "little")
            return bytes(out)
        pos = out.find(b"PK\x01\x02", pos + 4)
    raise AssertionError(f"{member} not in the archive")
