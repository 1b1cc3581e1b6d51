"""Hostile model files and resource limits: every size a file declares, and every size a caller asks for, is
bounded before it is allocated, and refused with one line (ModelFileError for a file, InputError for a request);
the memory budget is the process's own limit (mhdp._resources). Files are crafted from a small fitted model."""

import io
import json
import os
import subprocess
import sys
import textwrap
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mhdp import _modelfile, _resources
from mhdp.active import ActivePerception, RecognitionSettings
from mhdp.errors import InputError, ModelFileError
from mhdp.infogain import information_gain, label_information_gain
from conftest import patch_declared_size, read_model_file, write_model_file
from mhdp.model import MHDP

SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture(scope="module")
def fitted(synthetic_small):
    return MHDP(n_iter=5, random_state=0).fit(synthetic_small)


@pytest.fixture(scope="module")
def good_file(fitted, tmp_path_factory):
    return fitted.save(tmp_path_factory.mktemp("hostile") / "good.npz")


_read, _write = read_model_file, write_model_file


def _refused(path, *words, budget_peak=64 * 2**20):
    """Loading ``path`` raises one ModelFileError line holding ``words``, allocating under ``budget_peak`` bytes."""
    tracemalloc.start()
    try:
        with pytest.raises(ModelFileError) as exc:
            MHDP.load(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = str(exc.value)
    assert "\n" not in msg and "Traceback" not in msg, msg
    for w in words:
        assert w in msg, msg
    assert peak < budget_peak, f"{peak} bytes allocated before the refusal"
    return msg


# ---------------------------------------------------------------- sizes and names in the metadata
def _rep(key, mod, value, also=None):
    def f(meta, data):
        meta["representation"][key][mod] = value
        for k, v in (also or {}).items():
            meta["representation"][k][mod] = v
    return f


def _set(path, value):
    def f(meta, data):
        d = meta
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return f


def _rename_modality(new):
    def f(meta, data):
        old = meta["modalities"][0]
        meta["modalities"][0] = new
        for key in ("dims", "weights", "alpha0", "temper"):
            meta[key] = {(new if m == old else m): v for m, v in meta[key].items()}
        for key in ("resample", "balance", "variables", "features"):
            r = meta["representation"][key]
            meta["representation"][key] = {(new if m == old else m): v for m, v in r.items()}
        data[_modelfile.TRAINING + new] = data.pop(_modelfile.TRAINING + old)
    return f


def _ids(fn):
    def f(meta, data):
        meta["object_ids"] = fn(meta["object_ids"])
    return f


def _chains(n):
    def f(meta, data):
        meta["chains"].update(n_chains=n, best=0, ari=0.0, log_joint=[0.0], score=[0.0])
    return f


META = {  # case -> (mutation of (meta, data), words of the message)
    "resample_1e12": (_rep("resample", "m1", 10**12), ["resample", "10000000"]),
    "resample_1e30": (_rep("resample", "m1", 10**30), ["resample"]),
    "resample_float_1e30": (_rep("resample", "m1", 1e30), ["resample", "integer"]),
    "balance_1e12": (_rep("balance", "m1", 10**12), ["balance"]),
    "features_1e8": (_rep("features", "m1", 10**8, {"balance": 10**7}), ["features"]),
    "variables_1e9": (_rep("variables", "m1", 10**9), ["variables"]),
    "dims_2e31": (_set(["dims", "m1"], 2**31), ["dims"]),
    "dims_1e30": (_set(["dims", "m1"], 10**30), ["dims"]),
    "n_tables_1e30": (_set(["n_tables"], 10**30), ["n_tables"]),
    "n_chains_1e9": (_chains(10**9), ["n_chains"]),
    "chain_lists_short": (_chains(1000), ["log_joint"]),
    "seed_1e40": (_set(["seed"], 10**40), ["seed"]),
    "params_n_iter_1e12": (_set(["params", "n_iter"], 10**12), ["n_iter"]),
    "params_split_merge_1e12": (_set(["params", "split_merge"], 10**12), ["split_merge"]),
    "params_random_state_1e50": (_set(["params", "random_state"], 10**50), ["random_state"]),
    "params_representation_resample_1e30": (
        _set(["params", "representation"], {"balance": None, "variables": None, "resample": {"m1": 10**30}}),
        ["representation resample"]),
    "params_representation_resample_int_1e12": (
        _set(["params", "representation"], {"balance": None, "variables": None, "resample": 10**12}),
        ["representation resample"]),
    "params_representation_balance_1e12": (
        _set(["params", "representation"], {"balance": {"m2": 10**12}, "variables": "auto", "resample": None}),
        ["representation balance"]),
    "params_representation_unknown_modality": (
        _set(["params", "representation"], {"balance": {"zz": 5}, "variables": "auto", "resample": None}),
        ["unknown modalities"]),
    "object_ids_repeated": (_ids(lambda ids: [ids[0]] + ids[:-1]), ["distinct"]),
    "object_ids_all_the_same": (_ids(lambda ids: ["x"] * len(ids)), ["distinct"]),
    "object_id_escape_sequence": (_ids(lambda ids: ["\x1b[2J"] + ids[1:]), ["object id", "control"]),
    "object_id_empty": (_ids(lambda ids: [""] + ids[1:]), ["object id", "empty"]),
    "modality_parent_path": (_rename_modality("../x"), ["modality name", "path separator"]),
    "modality_absolute_path": (_rename_modality("/etc/x"), ["modality name", "path separator"]),
    "modality_dot_dot": (_rename_modality(".."), ["modality name"]),
    "modality_control_char": (_rename_modality("m\x07"), ["modality name", "control"]),
    "action_name_control_char": (_set(["actions"], {"look\x1b": ["m1"]}), ["action name", "control"]),
}


@pytest.mark.parametrize("case", sorted(META))
def test_metadata_sizes_and_names_are_bounded(case, good_file, tmp_path):
    meta, data = _read(good_file)
    mutate, words = META[case]
    mutate(meta, data)
    _refused(_write(tmp_path / "bad.npz", meta, data), "invalid mhdp model file", *words)


RAW_META = {
    "deeply_nested": '{"format": "mhdp-model", "x": ' + "[" * 100_000 + "]" * 100_000 + "}",
    "huge_integer": '{"format": "mhdp-model", "format_version": 1' + "0" * 5000 + "}",
}


@pytest.mark.parametrize("case", sorted(RAW_META))
def test_raw_metadata_is_refused(case, good_file, tmp_path):
    _, data = _read(good_file)
    _refused(_write(tmp_path / "bad.npz", None, data, raw_meta=RAW_META[case]), "model file")


# ---------------------------------------------------------------- declared sizes of the archive's members
def _npy_header(shape, descr="<i8"):
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue()


def _npy(arr):
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


_patch_declared_size = patch_declared_size


def _bomb(good_file, members, n_rows=63):
    """The good file with ``members`` (keys) replaced by a header claiming (n_rows, N) int64 counts, N chosen so
    that each declares just under :data:`MAX_MEMBER_BYTES`; the data itself is absent (never read)."""
    meta, data = _read(good_file)
    per = (_modelfile.MAX_MEMBER_BYTES - 4096) // (8 * n_rows)
    buf = io.BytesIO()
    sizes = {}
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("meta.npy", _npy(np.array(json.dumps(meta))))
        for key, arr in data.items():
            if key in members:
                head = _npy_header((n_rows, per))
                zf.writestr(key + ".npy", head)
                sizes[key + ".npy"] = len(head) + 8 * n_rows * per
            else:
                zf.writestr(key + ".npy", _npy(arr))
    blob = buf.getvalue()
    for name, size in sizes.items():
        assert size <= _modelfile.MAX_MEMBER_BYTES
        blob = _patch_declared_size(blob, name, size)
    return blob


BOMBS = {  # case -> (members claiming ~1 GiB each, budget or None, words)
    "five_members_add_up_to_5GiB": ([f"{_modelfile.TRAINING}m{i}" for i in range(1, 6)], None, ["in all"]),
    "twenty_members": ([f"{_modelfile.TRAINING}m{i}" for i in range(1, 21)], None, ["in all"]),
    "three_members_over_a_2GiB_budget": ([f"{_modelfile.TRAINING}m{i}" for i in range(1, 4)], 2 * 2**30,
                                         ["loading it would take", "memory", "allowed"]),
    "one_member_over_a_512MiB_budget": ([f"{_modelfile.TRAINING}m1"], 2**29, ["loading it would take"]),
}


@pytest.mark.parametrize("case", sorted(BOMBS))
def test_members_adding_up_are_refused_before_decompression(case, good_file, tmp_path, monkeypatch):
    members, budget, words = BOMBS[case]
    if budget is not None:
        monkeypatch.setattr(_resources, "memory_budget", lambda: budget)
    p = tmp_path / "bomb.npz"
    p.write_bytes(_bomb(good_file, members))
    read = []
    real = _modelfile._member_data
    monkeypatch.setattr(_modelfile, "_member_data", lambda zf, info, *a: read.append(info.filename) or real(zf, info, *a))
    _refused(p, "not an mhdp model file", *words)
    assert not [n for n in read if n != "meta.npy"], read  # no array was decompressed


def test_the_load_estimate_counts_what_loading_allocates(fitted, good_file, monkeypatch):
    """The estimate is an upper bound of what loading the good file allocates, and a budget under it refuses."""
    with zipfile.ZipFile(good_file) as zf:
        members = {i.filename[:-4]: i for i in zf.infolist()}
        headers = {k: _modelfile._member_header(zf, i, k, None) for k, i in members.items()}
    need = _modelfile._load_bytes(members, headers)
    tracemalloc.start()
    MHDP.load(good_file)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert need >= 0.5 * peak
    monkeypatch.setattr(_resources, "memory_budget", lambda: need - 1)
    _refused(good_file, "loading it would take")
    monkeypatch.setattr(_resources, "memory_budget", lambda: need)
    MHDP.load(good_file)


def test_total_cap_is_documented():
    assert _modelfile.MAX_MEMBER_BYTES < _modelfile.MAX_TOTAL_BYTES <= 2**32


# ---------------------------------------------------------------- requests beyond the limits (InputError)
def _obs(model, n_per_bin, mod="m1"):
    return {mod: np.full(model.dims_[mod], n_per_bin, dtype=np.int64)}


REQUESTS = {  # case -> (call(model), budget or None, words)
    "settings_samples_6e7": (lambda m: RecognitionSettings(n_samples=6 * 10**7), None, ["n_samples"]),
    "settings_burn_in_1e12": (lambda m: RecognitionSettings(burn_in=10**12), None, ["burn_in"]),
    "recognize_burn_in_1e12": (lambda m: m.recognize(_obs(m, 1), 10, burn_in=10**12), None, ["burn_in"]),
    "recognize_thin_1e9": (lambda m: m.recognize(_obs(m, 1), 10, thin=10**9), None, ["thin"]),
    "recognize_samples_1e9": (lambda m: m.recognize(_obs(m, 1), 10**9), None, ["lower n_samples"]),
    "observation_1e8_features_4_chains": (
        lambda m: ActivePerception(m, settings=RecognitionSettings.paper()).recognize(_obs(m, 10**7)), 2**30,
        ["10000000", "features", "resample"]),
    "observation_1e9_features_any_machine": (  # 4 chains of 1e9 features: ~380 GB
        lambda m: ActivePerception(m, settings=RecognitionSettings.paper()).recognize(_obs(m, 10**8)), None,
        ["features", "resample"]),
    "ig_k5000_virtual_1e7_features": (
        lambda m: _ig_of(m, "m2", features=10**7), None, ["information gain", "lower the posterior samples"]),
    "ig_k5000_under_a_small_budget": (lambda m: _ig_of(m, "m2"), 2**16, ["information gain"]),
}


def _ig_of(model, mod, features=None):
    ap = ActivePerception(model, settings=RecognitionSettings(n_samples=5000, n_chains=4))
    if features is not None:
        for member in ap.members:
            member.features = {**member.features, mod: features}
    rec = ap.members[0].recognize(_obs(model, 1, "m1"), random_state=0)
    return ap.members[0].set_gain(rec, [mod], random_state=0)


@pytest.mark.parametrize("case", sorted(REQUESTS))
def test_requests_beyond_the_limits_are_refused(case, fitted, monkeypatch):
    call, budget, words = REQUESTS[case]
    if budget is not None:
        monkeypatch.setattr(_resources, "memory_budget", lambda: budget)
        monkeypatch.setattr(_resources, "SMALL", 0)  # no estimate is too small to check at this budget
    tracemalloc.start()
    try:
        with pytest.raises(InputError) as exc:
            if case == "ig_k5000_under_a_small_budget":
                # the recognition fits, the information gain does not
                real = _resources.memory_budget
                monkeypatch.setattr(_resources, "memory_budget", lambda: 2**30)
                ap = ActivePerception(fitted, settings=RecognitionSettings(n_samples=5000, n_chains=4))
                rec = ap.members[0].recognize(_obs(fitted, 1, "m1"), random_state=0)
                monkeypatch.setattr(_resources, "memory_budget", real)
                ap.members[0].set_gain(rec, ["m2"], random_state=0)
            else:
                call(fitted)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = str(exc.value)
    assert "\n" not in msg, msg
    for w in words:
        assert w in msg, msg
    assert peak < 512 * 2**20, f"{peak} bytes allocated before the refusal"


IG_SHAPES = {  # case -> (K, [bins of each modality], features each, budget): the two 10^6-bin modalities
    "two_1e6_bin_modalities_k1000": (1000, [10**6, 10**6], 30, 4 * 2**30),
    "one_1e6_bin_modality_k5000": (5000, [10**6], 30, 16 * 2**30),
    "label_ig_1e6_bins_k5000": (5000, [10**6], 30, 16 * 2**30),
}


@pytest.mark.parametrize("case", sorted(IG_SHAPES))
def test_information_gain_estimates_its_memory(case, monkeypatch):
    k, dims, n, budget = IG_SHAPES[case]
    monkeypatch.setattr(_resources, "memory_budget", lambda: budget)
    rng = np.random.default_rng(0)
    pi = rng.dirichlet(np.ones(3), size=50)
    ems = [np.full((3, d), 1.0 / d) for d in dims]
    with pytest.raises(InputError, match="information gain .* would need about .* GiB"):
        if case.startswith("label"):
            label_information_gain(pi, np.eye(3), ems, [n] * len(dims), n_samples=k, random_state=0)
        else:
            information_gain(pi, ems, [n] * len(dims), n_samples=k, random_state=0)
    # the same shapes at a size that fits still run
    small = [np.full((3, 50), 1.0 / 50) for _ in dims]
    assert information_gain(pi, small, [n] * len(dims), n_samples=k, random_state=0).n_samples == k


def test_kernel_out_of_memory_is_one_line(fitted, monkeypatch):
    from mhdp import _recognize

    def boom(*a):
        raise SystemError("CPUDispatcher(recognize_many) returned a result with an exception set")

    monkeypatch.setattr(_recognize, "recognize_many", boom)
    with pytest.raises(InputError, match="ran out of memory"):
        fitted.recognize(_obs(fitted, 1), 10)


# ---------------------------------------------------------------- the budget is the process's own limit
def _cgroup(tmp_path, version, limit, used=0, cache=0):
    d = tmp_path / f"cg{version}"
    d.mkdir()
    if version == 2:
        (d / "memory.max").write_text(f"{limit}\n")
        (d / "memory.current").write_text(f"{used}\n")
        (d / "memory.stat").write_text(f"anon 5\ninactive_file {cache}\n")
    else:
        (d / "memory.limit_in_bytes").write_text(f"{limit}\n")
        (d / "memory.usage_in_bytes").write_text(f"{used}\n")
        (d / "memory.stat").write_text(f"cache 1\ntotal_inactive_file {cache}\n")
    return [(version, d)]


LIMITS = {  # case -> (physical, rlimits [(room, limit, what)], cgroup (version, limit, used, cache) or None, budget)
    "physical_only": (16 * 2**30, [], None, 8 * 2**30),
    "ulimit_v": (16 * 2**30, [(3 * 2**30, 4 * 2**30, "address-space limit (ulimit -v)")], None, 3 * 2**29),
    "rlimit_data_below_as": (16 * 2**30, [(6 * 2**30, 8 * 2**30, "address-space limit"), (2 * 2**30, 2 * 2**30, "data-segment limit")], None, 2**30),
    "cgroup_v2": (16 * 2**30, [], (2, 2 * 2**30, 0, 0), 2**30),
    "cgroup_v2_used_less_cache": (16 * 2**30, [], (2, 2 * 2**30, 2**30, 2**29), 3 * 2**28),
    "cgroup_v1": (16 * 2**30, [], (1, 4 * 2**30, 0, 0), 2 * 2**30),
    "cgroup_v2_max": (16 * 2**30, [], (2, "max", 0, 0), 8 * 2**30),
    "cgroup_v1_unlimited": (16 * 2**30, [], (1, 9223372036854771712, 0, 0), 8 * 2**30),
    "cgroup_above_physical": (2 * 2**30, [], (2, 64 * 2**30, 0, 0), 2**30),
    "smallest_of_all": (16 * 2**30, [(3 * 2**30, 3 * 2**30, "address-space limit")], (1, 2 * 2**30, 0, 0), 2**30),
    "nothing_known": (None, [], None, _resources.DEFAULT_BUDGET),
}


@pytest.mark.parametrize("case", sorted(LIMITS))
def test_budget_is_half_the_tightest_limit(case, tmp_path, monkeypatch):
    phys, rl, cg, budget = LIMITS[case]
    monkeypatch.setattr(_resources, "_physical", lambda: phys)
    monkeypatch.setattr(_resources, "_rlimits", lambda: list(rl))
    dirs = _cgroup(tmp_path, cg[0], *cg[1:]) if cg else []
    monkeypatch.setattr(_resources, "_cgroup_dirs", lambda: dirs)
    assert _resources.memory_budget() == budget
    text = _resources.describe_budget()
    assert _resources.gib(budget) in text
    if rl or (cg and cg[1] != "max" and cg[1] < 2**60 and cg[1] < phys):
        assert "limit" in text or "cgroup" in text, text


def test_every_check_uses_the_limit(fitted, monkeypatch):
    """A limit of the process refuses a fit, a recognition, an information gain and a model file alike."""
    monkeypatch.setattr(_resources, "_physical", lambda: 64 * 2**30)
    monkeypatch.setattr(_resources, "_cgroup_dirs", lambda: [])
    monkeypatch.setattr(_resources, "_rlimits", lambda: [(2**14, 2**14, "address-space limit (ulimit -v)")])
    for call in (lambda: fitted.recognize(_obs(fitted, 1), 1000),
                 lambda: information_gain(np.eye(3)[[0, 1, 2] * 10], [np.full((3, 20000), 5e-5)], [50],
                                          n_samples=500),  # 80 MB of draws
                 lambda: MHDP(n_iter=1).fit({"a": np.full((4, 3), 10**4)})):
        with pytest.raises(InputError, match="ulimit -v"):
            call()


_SUBPROCESS = textwrap.dedent("""
    import resource, sys
    import numpy as np
    limit = int(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from mhdp import _resources
    from mhdp.datasets import synthetic
    from mhdp.errors import InputError
    from mhdp.model import MHDP
    assert _resources.memory_budget() <= limit // 2, _resources.memory_budget()
    m = MHDP(n_iter=2, random_state=0).fit(synthetic(random_state=0))
    try:
        m.recognize({"m1": np.full(10, 10**7)}, 1000, n_chains=4)  # 1e8 features, 4 chains: ~38 GB
    except InputError as exc:
        print("REFUSED", exc)
""")


def test_rlimit_as_in_a_subprocess():
    limit = 3 * 2**30
    # few threads and malloc arenas: each reserves address space, which RLIMIT_AS counts
    env = {**os.environ, "PYTHONPATH": str(SRC), "NUMBA_NUM_THREADS": "2", "MALLOC_ARENA_MAX": "2",
           "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", _SUBPROCESS, str(limit)], capture_output=True, text=True, timeout=300,
                       env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "REFUSED" in r.stdout and "ulimit -v" in r.stdout, r.stdout


# ---------------------------------------------------------------- a saved file always loads: save applies the caps
SAVE_CAPS = {  # case -> (attribute of _modelfile set lower, words)
    "member_over_the_cap": ("MAX_MEMBER_BYTES", 4096, ["in one member"]),
    "members_over_the_total": ("MAX_TOTAL_BYTES", 20_000, ["a model file may hold"]),
    "meta_over_its_cap": ("_MAX_META_BYTES", 4096, ["meta", "in one member"]),
    "more_members_than_allowed": ("MAX_MEMBERS", 10, ["arrays, more than the 10"]),
}


@pytest.mark.parametrize("case", sorted(SAVE_CAPS))
def test_save_refuses_what_load_would(case, fitted, good_file, tmp_path, monkeypatch):
    name, value, words = SAVE_CAPS[case]
    monkeypatch.setattr(_modelfile, name, value)
    with pytest.raises(ModelFileError):
        MHDP.load(good_file)  # the file of this model exceeds the lowered cap ...
    with pytest.raises(InputError, match="cannot save") as exc:
        fitted.save(tmp_path / "m.npz")  # ... and so saving it is refused, nothing written
    for w in words:
        assert w in str(exc.value), str(exc.value)
    assert not (tmp_path / "m.npz").exists()


def test_save_estimates_at_least_the_declared_sizes(fitted, good_file):
    meta, data = _read(good_file)
    with zipfile.ZipFile(good_file) as zf:
        declared = {i.filename[:-4]: i.file_size for i in zf.infolist()}
    got = {}
    _modelfile.check_sizes(json.dumps(meta), data, lambda msg: got.setdefault("msg", msg))
    assert not got
    assert 4 * len(json.dumps(meta)) + 128 >= declared["meta"]
    for k, a in data.items():
        assert a.nbytes + 128 >= declared[k], k


CGROUP_FILES = {  # case -> (/proc/self/cgroup, folders under the cgroup root, the folders found, own group first)
    "v2_unified": ("0::/user.slice/app\n", ["cgroup.controllers", "user.slice/app"],
                   [(2, "user.slice/app"), (2, "user.slice"), (2, "")]),
    "v2_namespace_root": ("0::/\n", ["cgroup.controllers"], [(2, "")]),
    "v1_memory": ("4:memory:/docker/abc\n1:cpu:/docker/abc\n", ["memory/docker/abc"],
                  [(1, "memory/docker/abc"), (1, "memory/docker"), (1, "memory")]),
    "v1_path_not_mounted": ("4:memory:/docker/abc\n", ["memory"], [(1, "memory")]),
    "hybrid": ("4:cpu,memory:/a\n0::/a\n", ["memory/a", "unified/a"],
               [(1, "memory/a"), (1, "memory"), (2, "unified/a"), (2, "unified")]),
    "no_memory_controller": ("3:cpu:/a\n", ["cpu/a"], []),
}


@pytest.mark.parametrize("case", sorted(CGROUP_FILES))
def test_cgroup_folders_are_found(case, tmp_path):
    text, folders, want = CGROUP_FILES[case]
    root = tmp_path / "cg"
    for f in folders:
        if f == "cgroup.controllers":
            root.mkdir(exist_ok=True)
            (root / f).write_text("memory\n")
        else:
            (root / f).mkdir(parents=True)
    (tmp_path / "cgroup").write_text(text)
    got = _resources._cgroup_dirs(tmp_path / "cgroup", root)
    assert got == [(v, root / d if d else root) for v, d in want]


def test_an_archive_of_many_members_is_refused_before_its_directory_is_read(good_file, tmp_path, monkeypatch):
    buf = io.BytesIO(good_file.read_bytes())
    with zipfile.ZipFile(buf, "a", compression=zipfile.ZIP_STORED) as zf:
        for i in range(_modelfile.MAX_MEMBERS + 1):
            zf.writestr(f"training_counts/x{i}.npy", b"")
    p = tmp_path / "many.npz"
    p.write_bytes(buf.getvalue())
    opened = []
    monkeypatch.setattr(_modelfile.zipfile, "ZipFile", lambda *a, **k: opened.append(a) or zipfile.ZipFile(*a, **k))
    _refused(p, "members, more than the 4096 allowed")
    assert not opened


def test_an_encoder_file_whose_members_add_up_is_refused_before_decompression(tmp_path):
    """Feature-encoder files go through the same archive check as model files (mhdp._modelfile.check_archive_sizes)."""
    from mhdp.bof import FeatureEncoder

    rng = np.random.default_rng(0)
    ids = [f"o{j}" for j in range(10)]
    tables = {"v": {o: rng.normal(size=(5, 3)) for o in ids}}
    good = FeatureEncoder(words={"v": 3}, random_state=0).fit(tables, ids).save(tmp_path / "e.npz")
    buf = io.BytesIO()
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for info in src.infolist():
            zf.writestr(info.filename, src.read(info))
        for i in range(5):
            zf.writestr(f"pad{i}.npy", _npy_header((1,)))
    blob = buf.getvalue()
    for i in range(5):
        blob = _patch_declared_size(blob, f"pad{i}.npy", _modelfile.MAX_MEMBER_BYTES - 1)
    (tmp_path / "bomb.npz").write_bytes(blob)
    with pytest.raises(ModelFileError, match="in all"):
        FeatureEncoder.load(tmp_path / "bomb.npz")
