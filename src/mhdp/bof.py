"""Bag-of-features (BoF) encoding of raw feature vectors, one k-means codebook per modality.

Section 5.1 of the paper turns the raw sensor features of every object into histograms:
the 128-d SIFT descriptors of all images, the 13-d MFCC frames of the two sounds and the
3-d haptic joint-angle vectors are each quantised by a k-means codebook trained on all
training feature vectors of all objects pooled, and an object is then described, per
modality, by how many of its feature vectors fall on each codeword ("visual word").

:class:`Codebook` is that quantiser for one modality; :class:`BagOfFeatures` holds one
codebook per modality. :class:`QuantileBins` turns a modality given as one vector of continuous
measurements per object into a histogram of one feature per measurement (its quantile bin), the
shape that :class:`mhdp.MHDP` (``variables="auto"``) models with one categorical per measurement.  Both follow the scikit-learn estimator conventions (the
constructor only stores its parameters, fitted attributes end in ``_``) but take a list
of per-object ``(n_i, dim)`` arrays instead of one matrix.

A fitted :class:`BagOfFeatures` can be stored without pickle: :meth:`BagOfFeatures.state_dict`
returns plain numpy arrays (suitable for :func:`numpy.savez`) and
:meth:`BagOfFeatures.from_state_dict` rebuilds an encoder whose :meth:`~BagOfFeatures.transform`
gives identical histograms.

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> objects = [rng.normal(size=(40, 3)) for _ in range(4)]
>>> hist = Codebook(5, random_state=0).fit_transform(objects)
>>> hist.shape, hist.dtype.name, hist.sum(axis=1).tolist()
((4, 5), 'int64', [40, 40, 40, 40])
"""

from __future__ import annotations

import numbers
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.cluster import KMeans, MiniBatchKMeans
from sklearn.exceptions import ConvergenceWarning
from sklearn.metrics import pairwise_distances_argmin
from sklearn.utils.validation import check_is_fitted

from mhdp._modelfile import check_archive_sizes
from mhdp._validation import check_modality_name, check_random_state, is_int, spawn_seed
from mhdp.errors import DataError, InputError, ModelFileError

__all__ = ["PAPER_WORDS", "Codebook", "BagOfFeatures", "QuantileBins", "FeatureEncoder", "STATE_VERSION",
           "DEFAULT_WORDS", "SingleRowWarning"]

#: Codebook sizes used in the paper (section 5.1): vision, audio (shake), audio (hit), haptics.
PAPER_WORDS: dict[str, int] = {"v": 25, "as": 25, "ah": 25, "h": 5}

#: Version of the array layout written by :meth:`BagOfFeatures.state_dict`.
STATE_VERSION = 1

_STATE_PREFIX = "bof_"


# --------------------------------------------------------------------------- helpers


def _check_positive_int(value, name: str, *, allow_none: bool = False):
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (numbers.Integral, np.integer)) or int(value) < 1:
        raise InputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _as_object_list(features, modality) -> list:
    """Check that ``features`` is a sequence of per-object arrays and return it as a list."""
    if isinstance(features, np.ndarray) and features.ndim < 3:
        raise DataError(
            "expected a list with one (n_i, dim) array of feature vectors per object, "
            f"got a single array of shape {features.shape}",
            modality=modality,
        )
    if isinstance(features, (str, bytes, Mapping)) or not isinstance(features, (Sequence, np.ndarray)):
        raise DataError(
            "expected a list with one (n_i, dim) array of feature vectors per object, "
            f"got {type(features).__name__}",
            modality=modality,
        )
    return list(features)


def _validate_objects(features, *, dim, allow_empty: bool, modality, require_objects: bool):
    """Validate per-object feature arrays.

    Returns
    -------
    pooled : ndarray of shape (sum n_i, dim)
        All feature vectors stacked (float32 if every input is float32, else float64).
    counts : ndarray of shape (J,)
        Number of feature vectors of each object.
    dim : int or None
        Feature dimension (``None`` only when there are no vectors at all and ``dim`` was
        not given).
    """
    objects = _as_object_list(features, modality)
    if require_objects and not objects:
        raise DataError("no objects given (empty list)", modality=modality)

    arrays = []
    empty_dims = []  # (object index, dim) of empty (0, dim) arrays, checked once dim is known
    all_float32 = True
    for j, obj in enumerate(objects):
        try:
            arr = np.asarray(obj)
        except Exception as exc:  # ragged nested lists and the like
            raise DataError(f"object {j}: cannot be read as an array of feature vectors ({exc})", modality=modality) from None
        if arr.dtype.kind not in "biuf":
            if arr.dtype.kind == "O":
                try:
                    arr = arr.astype(np.float64)
                except (TypeError, ValueError):
                    arr = None
            if arr is None or arr.dtype.kind not in "biuf":
                raise DataError(
                    f"object {j}: feature vectors must be real numbers, got dtype {np.asarray(obj).dtype}",
                    modality=modality,
                )
        if arr.size == 0 and arr.ndim in (1, 2):
            # No feature vectors for this object: shape (0,), (0, dim) or (0, 0).
            if arr.ndim == 2 and arr.shape[0] > 0:
                raise DataError(f"object {j}: feature vectors of dimension 0", modality=modality)
            if not allow_empty:
                raise DataError(
                    f"object {j} has no feature vectors (pass allow_empty=True to encode it as an all-zero histogram)",
                    modality=modality,
                )
            if arr.ndim == 2 and arr.shape[1] > 0:
                empty_dims.append((j, arr.shape[1]))
            arrays.append(None)
            continue
        if arr.ndim != 2:
            raise DataError(
                f"object {j}: expected a 2-D (n_vectors, dim) array, got shape {arr.shape}",
                modality=modality,
            )
        if dim is None:
            dim = arr.shape[1]
        elif arr.shape[1] != dim:
            raise DataError(
                f"object {j}: feature vectors have dimension {arr.shape[1]}, expected {dim}",
                modality=modality,
            )
        if arr.dtype.kind == "f":
            finite = np.isfinite(arr)
            if not finite.all():
                row, col = np.argwhere(~finite)[0]
                raise DataError(
                    f"object {j}, feature vector {row} (column {col}) is not finite ({arr[row, col]})",
                    modality=modality,
                )
        if arr.dtype != np.float32:
            all_float32 = False
        arrays.append(arr)

    for j, d in empty_dims:
        if dim is not None and d != dim:
            raise DataError(f"object {j}: feature vectors have dimension {d}, expected {dim}", modality=modality)
        dim = d if dim is None else dim

    counts = np.array([0 if a is None else a.shape[0] for a in arrays], dtype=np.int64)
    dtype = np.float32 if all_float32 else np.float64
    present = [a for a in arrays if a is not None]
    if present:
        pooled = np.concatenate([a.astype(dtype, copy=False) for a in present], axis=0)
    else:
        pooled = np.empty((0, 0 if dim is None else dim), dtype=dtype)
    return pooled, counts, dim


def _histograms(labels: np.ndarray, counts: np.ndarray, n_words: int) -> np.ndarray:
    """Per-object word counts from the word labels of the pooled vectors."""
    owner = np.repeat(np.arange(counts.size, dtype=np.int64), counts)
    flat = np.bincount(owner * n_words + labels, minlength=counts.size * n_words)
    return flat.reshape(counts.size, n_words).astype(np.int64, copy=False)


# --------------------------------------------------------------------------- Codebook


class Codebook(BaseEstimator):
    """k-means codebook that turns per-object feature vectors into word-count histograms.

    Parameters
    ----------
    n_words : int
        Number of codewords (k-means clusters), i.e. the dimension of the histograms.
    random_state : None, int or numpy.random.Generator, default=None
        Seeds the k-means initialisation; the same int gives an identical codebook.  A
        Generator is advanced by one draw per :meth:`fit`.
    n_init : int, default=4
        Number of k-means restarts; the run with the lowest inertia is kept.
    max_iter : int, default=300
        Maximum number of k-means iterations per restart.
    tol : float, default=1e-4
        Relative tolerance of :class:`sklearn.cluster.KMeans`.
    allow_empty : bool, default=False
        If True, an object without any feature vector is encoded as an all-zero histogram;
        otherwise it raises :class:`~mhdp.errors.DataError`.
    minibatch_above : int or None, default=200_000
        When more than this many feature vectors are pooled for :meth:`fit`,
        :class:`sklearn.cluster.MiniBatchKMeans` is used instead of the exact (Lloyd)
        :class:`sklearn.cluster.KMeans`.  ``None`` always uses the exact algorithm.
    batch_size : int, default=4096
        Mini-batch size of :class:`~sklearn.cluster.MiniBatchKMeans`.
    modality : str or None, default=None
        Name of the modality, only used in error messages.

    Attributes
    ----------
    cluster_centers_ : ndarray of shape (n_words, n_features_in_)
        The codewords (float64).
    n_features_in_ : int
        Dimension of the feature vectors seen during :meth:`fit`.
    algorithm_ : {"kmeans", "minibatch"}
        The clustering algorithm that was used.
    inertia_ : float
        Sum of squared distances of the training vectors to their nearest codeword.

    Notes
    -----
    Vectors are assigned to the nearest codeword in Euclidean distance (ties go to the
    lower word index), by :meth:`transform` in every case, so ``fit_transform(X)`` equals
    ``fit(X).transform(X)`` and a codebook rebuilt by :meth:`from_centers` encodes
    identically.  The int seed given to scikit-learn is
    ``spawn_seed(check_random_state(random_state)) % 2**32``.
    """

    def __init__(
        self,
        n_words,
        random_state=None,
        n_init=4,
        max_iter=300,
        tol=1e-4,
        allow_empty=False,
        minibatch_above=200_000,
        batch_size=4096,
        modality=None,
    ):
        self.n_words = n_words
        self.random_state = random_state
        self.n_init = n_init
        self.max_iter = max_iter
        self.tol = tol
        self.allow_empty = allow_empty
        self.minibatch_above = minibatch_above
        self.batch_size = batch_size
        self.modality = modality

    # -- fitting -------------------------------------------------------------------

    def _fit_pooled(self, pooled: np.ndarray, n_objects: int):
        n_words = _check_positive_int(self.n_words, "n_words")
        n_init = _check_positive_int(self.n_init, "n_init")
        max_iter = _check_positive_int(self.max_iter, "max_iter")
        batch_size = _check_positive_int(self.batch_size, "batch_size")
        minibatch_above = _check_positive_int(self.minibatch_above, "minibatch_above", allow_none=True)
        n_vectors = pooled.shape[0]
        if n_vectors < n_words:
            raise DataError(
                f"only {n_vectors} feature vectors pooled over {n_objects} objects, "
                f"fewer than n_words={n_words}: cannot train {n_words} codewords",
                modality=self.modality,
            )
        seed = spawn_seed(check_random_state(self.random_state)) % 2**32
        use_minibatch = minibatch_above is not None and n_vectors > minibatch_above
        if use_minibatch:
            km = MiniBatchKMeans(
                n_clusters=n_words,
                n_init=n_init,
                max_iter=max_iter,
                batch_size=batch_size,
                random_state=seed,
            )
        else:
            km = KMeans(n_clusters=n_words, n_init=n_init, max_iter=max_iter, tol=self.tol, random_state=seed)
        with warnings.catch_warnings():
            # Reported below as a DataError instead.
            warnings.filterwarnings("ignore", message="Number of distinct clusters", category=ConvergenceWarning)
            km.fit(pooled)
        centers = np.asarray(km.cluster_centers_, dtype=np.float64)
        n_distinct = np.unique(centers, axis=0).shape[0]
        if n_distinct < n_words:
            raise DataError(
                f"the {n_vectors} pooled feature vectors contain fewer than n_words={n_words} "
                f"distinct vectors (only {n_distinct} distinct codewords found)",
                modality=self.modality,
            )
        self.cluster_centers_ = centers
        self.n_features_in_ = int(pooled.shape[1])
        self.algorithm_ = "minibatch" if use_minibatch else "kmeans"
        self.inertia_ = float(km.inertia_)
        return self

    def fit(self, features_per_object, y=None):
        """Train the codebook on all feature vectors of all objects pooled.

        Parameters
        ----------
        features_per_object : list of array-like of shape (n_i, dim)
            The feature vectors of each object (all objects must share ``dim``).
        y : ignored

        Returns
        -------
        self : Codebook

        Raises
        ------
        mhdp.errors.DataError
            If an array is not 2-D, holds NaN/inf, has the wrong dimension, an object has no
            vector while ``allow_empty`` is False, or fewer than ``n_words`` (distinct)
            vectors are pooled.
        """
        pooled, counts, _ = _validate_objects(
            features_per_object, dim=None, allow_empty=bool(self.allow_empty), modality=self.modality, require_objects=True
        )
        return self._fit_pooled(pooled, counts.size)

    # -- encoding ------------------------------------------------------------------

    def _encode_pooled(self, pooled: np.ndarray, counts: np.ndarray) -> np.ndarray:
        n_words = self.cluster_centers_.shape[0]
        if pooled.shape[0] == 0:
            return np.zeros((counts.size, n_words), dtype=np.int64)
        labels = pairwise_distances_argmin(pooled.astype(np.float64, copy=False), self.cluster_centers_)
        return _histograms(labels.astype(np.int64, copy=False), counts, n_words)

    def predict(self, X) -> np.ndarray:
        """Word index (nearest codeword) of every row of one ``(n, dim)`` array.

        Parameters
        ----------
        X : array-like of shape (n, dim)

        Returns
        -------
        labels : ndarray of shape (n,), dtype int64
        """
        check_is_fitted(self, "cluster_centers_")
        pooled, _, _ = _validate_objects(
            [X], dim=self.n_features_in_, allow_empty=True, modality=self.modality, require_objects=False
        )
        if pooled.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        return pairwise_distances_argmin(pooled.astype(np.float64, copy=False), self.cluster_centers_).astype(np.int64)

    def transform(self, features_per_object) -> np.ndarray:
        """Encode each object as the counts of its feature vectors per codeword.

        Parameters
        ----------
        features_per_object : list of array-like of shape (n_i, dim)

        Returns
        -------
        histograms : ndarray of shape (J, n_words), dtype int64
            Row ``j`` sums to ``n_j``, the number of feature vectors of object ``j``.

        Raises
        ------
        mhdp.errors.DataError
            On bad arrays, as for :meth:`fit`.
        """
        check_is_fitted(self, "cluster_centers_")
        pooled, counts, _ = _validate_objects(
            features_per_object,
            dim=self.n_features_in_,
            allow_empty=bool(self.allow_empty),
            modality=self.modality,
            require_objects=False,
        )
        return self._encode_pooled(pooled, counts)

    def fit_transform(self, features_per_object, y=None) -> np.ndarray:
        """Fit the codebook and encode the same objects (validates the input once).

        Parameters
        ----------
        features_per_object : list of array-like of shape (n_i, dim)
        y : ignored

        Returns
        -------
        histograms : ndarray of shape (J, n_words), dtype int64
        """
        pooled, counts, _ = _validate_objects(
            features_per_object, dim=None, allow_empty=bool(self.allow_empty), modality=self.modality, require_objects=True
        )
        self._fit_pooled(pooled, counts.size)
        return self._encode_pooled(pooled, counts)

    # -- plain-array state -------------------------------------------------------

    @classmethod
    def from_centers(cls, centers, *, allow_empty=False, modality=None) -> "Codebook":
        """Rebuild a fitted codebook from its codewords.

        Parameters
        ----------
        centers : array-like of shape (n_words, dim)
            Finite codewords, e.g. a stored ``cluster_centers_``.
        allow_empty : bool, default=False
        modality : str or None, default=None

        Returns
        -------
        codebook : Codebook
            Fitted; ``algorithm_`` is ``"stored"`` and ``inertia_`` is NaN.
        """
        arr = np.asarray(centers)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1 or arr.dtype.kind not in "biuf":
            raise ModelFileError(
                f"codebook centers for modality {modality!r} must be a non-empty 2-D real array, "
                f"got shape {arr.shape} and dtype {arr.dtype}"
            )
        arr = arr.astype(np.float64)
        if not np.isfinite(arr).all():
            raise ModelFileError(f"codebook centers for modality {modality!r} contain NaN or inf")
        book = cls(arr.shape[0], allow_empty=allow_empty, modality=modality)
        book.cluster_centers_ = arr
        book.n_features_in_ = int(arr.shape[1])
        book.algorithm_ = "stored"
        book.inertia_ = float("nan")
        return book


# --------------------------------------------------------------------------- BagOfFeatures


class BagOfFeatures(BaseEstimator):
    """One :class:`Codebook` per modality: raw feature vectors to MHDP count histograms.

    Parameters
    ----------
    n_words : dict of str to int
        Codebook size per modality, e.g. :data:`PAPER_WORDS`.
    random_state : None, int or numpy.random.Generator, default=None
        Seeds every codebook.  One child seed is drawn per modality, in sorted order of the
        modality names, so the same int gives identical codebooks whatever the dict order.
    n_init, max_iter, allow_empty, minibatch_above : see :class:`Codebook`
        Shared by all codebooks.

    Attributes
    ----------
    codebooks_ : dict of str to Codebook
        The fitted codebook of each modality, in the order of ``n_words``.
    modalities_ : list of str
        The modality names.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(1)
    >>> feats = {"v": [rng.normal(size=(30, 8)) for _ in range(3)],
    ...          "h": [rng.normal(size=(10, 3)) for _ in range(3)]}
    >>> bof = BagOfFeatures({"v": 6, "h": 2}, random_state=0)
    >>> {m: h.shape for m, h in bof.fit_transform(feats).items()}
    {'v': (3, 6), 'h': (3, 2)}
    >>> again = BagOfFeatures.from_state_dict(bof.state_dict())
    >>> all((again.transform(feats)[m] == bof.transform(feats)[m]).all() for m in feats)
    True
    """

    def __init__(self, n_words, random_state=None, n_init=4, max_iter=300, allow_empty=False, minibatch_above=200_000):
        self.n_words = n_words
        self.random_state = random_state
        self.n_init = n_init
        self.max_iter = max_iter
        self.allow_empty = allow_empty
        self.minibatch_above = minibatch_above

    def _checked_n_words(self) -> dict[str, int]:
        if not isinstance(self.n_words, Mapping) or not self.n_words:
            raise InputError(f"n_words must be a non-empty dict of modality name to int, got {self.n_words!r}")
        out = {}
        for m, k in self.n_words.items():
            if not isinstance(m, str) or not m:
                raise InputError(f"modality names must be non-empty strings, got {m!r}")
            out[m] = _check_positive_int(k, f"n_words[{m!r}]")
        return out

    def _check_modalities(self, features, known, *, require_all: bool) -> dict:
        if not isinstance(features, Mapping):
            raise DataError(f"expected a dict of modality name to list of arrays, got {type(features).__name__}")
        for m in features:
            if m not in known:
                raise DataError(f"unknown modality (known: {', '.join(map(repr, known))})", modality=m)
        if require_all:
            for m in known:
                if m not in features:
                    raise DataError("no feature vectors given for this modality", modality=m)
        if not features:
            raise DataError("no modality given")
        n_objects = {}
        for m in features:
            n_objects[m] = len(_as_object_list(features[m], m))
        first = next(iter(n_objects))
        for m, n in n_objects.items():
            if n != n_objects[first]:
                raise DataError(
                    f"{n} objects given, but {n_objects[first]} for modality {first!r}: "
                    "every modality must list the same objects",
                    modality=m,
                )
        return features

    def _make_codebooks(self) -> dict[str, Codebook]:
        n_words = self._checked_n_words()
        rng = check_random_state(self.random_state)
        seeds = {m: spawn_seed(rng) for m in sorted(n_words)}
        return {
            m: Codebook(
                k,
                random_state=seeds[m],
                n_init=self.n_init,
                max_iter=self.max_iter,
                allow_empty=self.allow_empty,
                minibatch_above=self.minibatch_above,
                modality=m,
            )
            for m, k in n_words.items()
        }

    def fit(self, features, y=None):
        """Train one codebook per modality.

        Parameters
        ----------
        features : dict of str to list of array-like of shape (n_i, dim_m)
            For every modality of ``n_words``, the feature vectors of each object.
        y : ignored

        Returns
        -------
        self : BagOfFeatures

        Raises
        ------
        mhdp.errors.DataError
            Unknown or missing modality, different object counts across modalities, or any
            error of :meth:`Codebook.fit` (naming the modality).
        """
        books = self._make_codebooks()
        self._check_modalities(features, list(books), require_all=True)
        for m, book in books.items():
            book.fit(features[m])
        self.codebooks_ = books
        self.modalities_ = list(books)
        return self

    def transform(self, features) -> dict[str, np.ndarray]:
        """Encode objects as count histograms, per given modality.

        Parameters
        ----------
        features : dict of str to list of array-like of shape (n_i, dim_m)
            Any non-empty subset of the fitted modalities.

        Returns
        -------
        histograms : dict of str to ndarray of shape (J, n_words[m]), dtype int64

        Raises
        ------
        mhdp.errors.DataError
            Unknown modality, different object counts across modalities, or bad arrays.
        """
        check_is_fitted(self, "codebooks_")
        self._check_modalities(features, self.modalities_, require_all=False)
        return {m: self.codebooks_[m].transform(features[m]) for m in features}

    def fit_transform(self, features, y=None) -> dict[str, np.ndarray]:
        """Fit all codebooks and encode the same objects.

        Parameters
        ----------
        features : dict of str to list of array-like of shape (n_i, dim_m)
        y : ignored

        Returns
        -------
        histograms : dict of str to ndarray of shape (J, n_words[m]), dtype int64
        """
        books = self._make_codebooks()
        self._check_modalities(features, list(books), require_all=True)
        out = {m: book.fit_transform(features[m]) for m, book in books.items()}
        self.codebooks_ = books
        self.modalities_ = list(books)
        return out

    # -- plain-array state -------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The fitted codebooks as plain numpy arrays (no object arrays, no pickle needed).

        Returns
        -------
        state : dict of str to ndarray
            ``bof_version`` (int64 scalar), ``bof_modalities`` (unicode array of names),
            ``bof_allow_empty`` (bool array, one per modality) and ``bof_centers_<i>``
            (float64 ``(n_words, dim)`` centers of the ``i``-th modality).  The ``bof_``
            prefix lets the arrays share one ``.npz`` with other model arrays.
        """
        check_is_fitted(self, "codebooks_")
        state = {
            _STATE_PREFIX + "version": np.array(STATE_VERSION, dtype=np.int64),
            _STATE_PREFIX + "modalities": np.array(self.modalities_, dtype=np.str_),
            _STATE_PREFIX + "allow_empty": np.array(
                [bool(self.codebooks_[m].allow_empty) for m in self.modalities_], dtype=bool
            ),
        }
        for i, m in enumerate(self.modalities_):
            state[f"{_STATE_PREFIX}centers_{i}"] = self.codebooks_[m].cluster_centers_.copy()
        return state

    @classmethod
    def from_state_dict(cls, state) -> "BagOfFeatures":
        """Rebuild a fitted encoder from :meth:`state_dict` arrays.

        Parameters
        ----------
        state : mapping of str to ndarray
            E.g. the dict itself or ``numpy.load(path)`` of a saved ``.npz``; keys without the
            ``bof_`` prefix are ignored.

        Returns
        -------
        bof : BagOfFeatures
            Its :meth:`transform` gives the same histograms as the encoder that was saved.

        Raises
        ------
        mhdp.errors.ModelFileError
            Missing keys, an unknown version or malformed arrays.
        """
        def get(key):
            try:
                return np.asarray(state[_STATE_PREFIX + key])
            except KeyError:
                raise ModelFileError(f"bag-of-features state lacks the array {_STATE_PREFIX + key!r}") from None

        version = get("version")
        if version.shape != () or version.dtype.kind not in "iu" or int(version) != STATE_VERSION:
            raise ModelFileError(
                f"unsupported bag-of-features state version {version!r} (this library reads {STATE_VERSION})"
            )
        modalities = get("modalities")
        allow_empty = get("allow_empty")
        if modalities.ndim != 1 or modalities.dtype.kind != "U" or modalities.size == 0:
            raise ModelFileError("bag-of-features state: 'bof_modalities' must be a 1-D array of names")
        if allow_empty.shape != modalities.shape or allow_empty.dtype != bool:
            raise ModelFileError("bag-of-features state: 'bof_allow_empty' must be one bool per modality")
        names = [check_modality_name(str(m), error=ModelFileError) for m in modalities]
        if len(set(names)) != len(names):
            raise ModelFileError("bag-of-features state: duplicate modality names")
        books = {
            m: Codebook.from_centers(get(f"centers_{i}"), allow_empty=bool(allow_empty[i]), modality=m)
            for i, m in enumerate(names)
        }
        allow = bool(allow_empty.all())
        bof = cls({m: b.cluster_centers_.shape[0] for m, b in books.items()}, allow_empty=allow)
        bof.codebooks_ = books
        bof.modalities_ = names
        return bof


# --------------------------------------------------------------------------- quantile bins


class QuantileBins(BaseEstimator):
    """Continuous measurements as a histogram of one feature per variable, in its quantile bin.

    Each of the V columns of a (J, V) matrix (one row per object) is cut at its
    training quantiles into ``n_bins`` bins; an object's histogram has
    ``V * n_bins`` bins, variable ``v`` owning bins ``v * n_bins ..
    (v + 1) * n_bins - 1``, with exactly one feature in each variable's block.
    :class:`mhdp.MHDP` recognises that shape (``variables="auto"``) and gives
    every variable a categorical of its own; a plain histogram model would
    treat the V features as exchangeable and favour merging categories.

    Parameters
    ----------
    n_bins : int, default=8
        Bins per variable (at least 2). A variable with fewer distinct
        training quantiles uses fewer of them (ties are never split).
    allow_missing : bool, default=False
        If True, a NaN gives its variable no feature (that object's block of
        the variable is all zero); otherwise it raises
        :class:`~mhdp.errors.DataError`.

    Attributes
    ----------
    edges_ : ndarray of shape (V, n_bins - 1)
        Inner bin edges per variable (``+inf`` pads the edges of a variable
        with tied quantiles); a value ``x`` falls in bin
        ``searchsorted(edges_[v], x, side="right")``. A plain array: store it
        with :func:`numpy.savez` and rebuild with :meth:`from_edges`.
    n_variables_ : int

    Examples
    --------
    >>> import numpy as np
    >>> x = np.random.default_rng(0).normal(size=(20, 3))
    >>> h = QuantileBins(4).fit_transform(x)
    >>> h.shape, set(h.reshape(20, 3, 4).sum(axis=2).ravel().tolist())
    ((20, 12), {1})
    """

    def __init__(self, n_bins: int = 8, allow_missing: bool = False):
        self.n_bins = n_bins
        self.allow_missing = allow_missing

    def _check(self, x, what, modality=None):
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{what} must be a (objects, variables) array of real numbers ({exc})", modality=modality) from None
        if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
            raise DataError(f"{what} must be a non-empty (objects, variables) array, got shape {a.shape}", modality=modality)
        bad = ~np.isfinite(a) if not self.allow_missing else np.isinf(a)
        if bad.any():
            j, v = map(int, np.argwhere(bad)[0])
            raise DataError(f"variable {v}: {a[j, v]} is not a finite number"
                            + ("" if self.allow_missing else " (allow_missing=True makes NaN 'not measured')"),
                            row=j + 1, modality=modality)
        return a

    def fit(self, X, y=None) -> "QuantileBins":
        """Bin edges from the training objects' quantiles (``X``: (J, V), J >= 2)."""
        n_bins = _check_positive_int(self.n_bins, "n_bins")
        if n_bins < 2:
            raise InputError(f"n_bins must be at least 2, got {n_bins}")
        a = self._check(X, "X")
        if a.shape[0] < 2:
            raise DataError(f"at least 2 objects are needed to place quantile bins, got {a.shape[0]}")
        qs = np.linspace(0.0, 1.0, n_bins + 1)[1:-1]
        edges = np.full((a.shape[1], n_bins - 1), np.inf)
        for v in range(a.shape[1]):
            col = a[:, v][~np.isnan(a[:, v])]
            if col.size == 0:
                raise DataError(f"variable {v} is missing (NaN) for every training object")
            e = np.unique(np.quantile(col, qs))
            edges[v, : e.size] = e
        self.edges_ = edges
        self.n_variables_ = int(a.shape[1])
        return self

    @classmethod
    def from_edges(cls, edges, allow_missing: bool = False) -> "QuantileBins":
        """A fitted encoder from stored :attr:`edges_`."""
        e = np.asarray(edges, dtype=np.float64)
        if e.ndim != 2 or e.shape[0] < 1 or e.shape[1] < 1 or np.isnan(e).any() or np.any(np.diff(e, axis=1) < 0):
            raise InputError("edges must be a (variables, n_bins - 1) array of non-decreasing numbers")
        enc = cls(n_bins=e.shape[1] + 1, allow_missing=allow_missing)
        enc.edges_ = e.copy()
        enc.n_variables_ = int(e.shape[0])
        return enc

    def transform(self, X) -> np.ndarray:
        """(J, V * n_bins) int64 histograms, one feature per variable (none for a missing value)."""
        check_is_fitted(self, "edges_")
        a = self._check(X, "X")
        V, nb = self.edges_.shape[0], self.edges_.shape[1] + 1
        if a.shape[1] != V:
            raise DataError(f"expected {V} variables per object (as in training), got {a.shape[1]}")
        out = np.zeros((a.shape[0], V * nb), dtype=np.int64)
        rows = np.arange(a.shape[0])
        for v in range(V):
            col = a[:, v]
            seen = ~np.isnan(col)
            b = np.searchsorted(self.edges_[v], col[seen], side="right")
            out[rows[seen], v * nb + b] = 1
        return out

    def fit_transform(self, X, y=None) -> np.ndarray:
        return self.fit(X).transform(X)


# --------------------------------------------------------------------------- raw feature tables

#: Format of the files written by :meth:`FeatureEncoder.save`.
ENCODER_FORMAT = "mhdp-features"
ENCODER_VERSION = 1
#: Default codebook size of :class:`FeatureEncoder` (the paper's for vision and both sounds).
DEFAULT_WORDS = 25


class SingleRowWarning(UserWarning):
    """A codebook is fitted on a modality of one row per object (measurements want quantile bins)."""


class FeatureEncoder(BaseEstimator):
    """Raw feature tables to MHDP histograms: a :class:`Codebook` per modality of feature vectors, and
    :class:`QuantileBins` per modality of measurements (one row per object).

    This is what ``mhdp bof fit`` / ``mhdp bof transform`` run: fitted on the training objects, it encodes training
    and new objects alike, and it is saved without pickle.

    Parameters
    ----------
    words : int or dict of str to int, optional
        Codebook size of every modality not in ``quantile`` (an int; default :data:`DEFAULT_WORDS`), or per
        modality (a dict naming every such modality, unless ``quantile`` is an int).
    quantile : int or dict of str to int, optional
        Modalities of continuous measurements, one row per object, and their bins per measurement: a dict, or an
        int for every modality not named in a ``words`` dict (then ``words`` may not be an int too).
    random_state : None, int or numpy.random.Generator, default=None
        Seeds the codebooks (:class:`BagOfFeatures`); quantile bins are deterministic.

    Attributes
    ----------
    modalities_ : list of str
    kinds_ : dict
        Modality -> ``"codebook"`` or ``"quantile"``.
    dims_ : dict
        Modality -> dimension of its raw rows (feature vector length, or number of measurements).
    bof_ : BagOfFeatures or None
        The codebooks.
    quantile_ : dict
        Modality -> fitted :class:`QuantileBins`.

    Notes
    -----
    ``tables`` (as :func:`mhdp.rawdata.read_feature_folder` returns them) map modality -> object id -> ``(n, D)``
    rows. An object without rows in a modality is unobserved there: an all-zero histogram. A quantile modality
    takes exactly one row per observed object.

    A codebook modality whose every observed object has a single row (measurements, most likely) is fitted as
    asked, with a :class:`SingleRowWarning`: its codebook clusters the objects themselves, one word each, where
    quantile bins would keep each measurement.
    """

    def __init__(self, words=None, quantile=None, random_state=None):
        self.words = words
        self.quantile = quantile
        self.random_state = random_state

    def _plan(self, tables) -> dict:
        if not isinstance(tables, Mapping) or not tables:
            raise InputError("tables must map modality names to {object id: rows}")
        mods = [check_modality_name(m) for m in tables]
        words = DEFAULT_WORDS if self.words is None else self.words
        if is_int(self.quantile) or isinstance(self.quantile, float):
            if self.words is not None and not isinstance(self.words, Mapping):
                raise InputError("words and quantile are both one number for every modality: give one of them per "
                                 "modality (e.g. words={'v': 25} with quantile=4)")
            q = {m: self.quantile for m in mods if not (isinstance(words, Mapping) and m in words)}
        elif self.quantile is not None and not isinstance(self.quantile, Mapping):
            raise InputError(f"quantile must be an int or a dict of modality name to bins, got {self.quantile!r}")
        else:
            q = dict(self.quantile or {})
        unknown = sorted(set(q) - set(mods))
        if unknown:
            raise InputError(f"quantile names modality {unknown[0]!r}, which has no feature table (tables: {mods})")
        for m, b in q.items():
            q[m] = _check_positive_int(b, f"quantile[{m!r}]")
            if q[m] < 2:
                raise InputError(f"quantile[{m!r}] must be at least 2 bins, got {q[m]}")
        if isinstance(words, Mapping):
            w = dict(words)
            unknown = sorted(set(w) - set(mods))
            if unknown:
                raise InputError(f"words names modality {unknown[0]!r}, which has no feature table (tables: {mods})")
            both = sorted(set(w) & set(q))
            if both:
                raise InputError(f"modality {both[0]!r} is given both words and quantile bins")
            missing = [m for m in mods if m not in w and m not in q]
            if missing:
                raise InputError(f"modality {missing[0]!r} has neither a codebook size (words) nor quantile bins")
        else:
            w = {m: words for m in mods if m not in q}
        w = {m: _check_positive_int(k, f"words[{m!r}]") for m, k in w.items()}
        return {m: ("quantile", q[m]) if m in q else ("codebook", w[m]) for m in mods}

    @staticmethod
    def _dim(rows_by_object, modality) -> int:
        dims = {np.asarray(x).shape[1] for x in rows_by_object.values()}
        if len(dims) != 1:
            raise DataError(f"feature vectors of different lengths {sorted(dims)}", modality=modality)
        return dims.pop()

    @staticmethod
    def _vectors(rows_by_object, object_ids, dim):
        return [np.asarray(rows_by_object[o], dtype=np.float64) if o in rows_by_object else np.zeros((0, dim))
                for o in object_ids]

    def _measurements(self, m, rows_by_object, object_ids, dim) -> np.ndarray:
        X = np.full((len(object_ids), dim), np.nan)
        for j, o in enumerate(object_ids):
            if o in rows_by_object:
                r = np.asarray(rows_by_object[o], dtype=np.float64)
                if r.shape[0] != 1:
                    hint = ("; quantile=N (--quantile N) makes every modality not named in words one of measurements"
                            if is_int(self.quantile) else "")
                    raise DataError(f"object {o!r} has {r.shape[0]} rows; a modality of measurements takes one row "
                                    f"per object{hint}", modality=m)
                X[j] = r[0]
        return X

    def fit(self, tables, object_ids):
        """Fit every modality's encoder on the training objects ``object_ids``.

        Raises
        ------
        mhdp.errors.InputError
            Settings that do not match the tables.
        mhdp.errors.DataError
            Rows of different lengths, a quantile modality with several rows for one object, too few vectors for a
            codebook (naming the modality).
        """
        plan = self._plan(tables)
        ids = list(object_ids)
        dims = {m: self._dim(tables[m], m) for m in plan}
        books = {m: k for m, (kind, k) in plan.items() if kind == "codebook"}
        for m, k in books.items():
            rows = [np.shape(tables[m][o])[0] for o in ids if o in tables[m]]
            if rows and max(rows) == 1:
                warnings.warn(
                    f"modality {m!r} has one row per object: its codebook of {k} words clusters the {len(rows)} "
                    "objects themselves and gives each one feature; if the rows are measurements, bin them instead "
                    f"(quantile={{{m!r}: 8}}; mhdp bof fit --quantile {m}=8)", SingleRowWarning, stacklevel=2)
        self.bof_ = None
        if books:
            self.bof_ = BagOfFeatures(books, random_state=self.random_state, allow_empty=True)
            self.bof_.fit({m: self._vectors(tables[m], ids, dims[m]) for m in books})
        self.quantile_ = {}
        for m, (kind, b) in plan.items():
            if kind == "quantile":
                self.quantile_[m] = QuantileBins(b, allow_missing=True).fit(
                    self._measurements(m, tables[m], ids, dims[m]))
        self.modalities_ = list(plan)
        self.kinds_ = {m: kind for m, (kind, _) in plan.items()}
        self.dims_ = dims
        return self

    def transform(self, tables, object_ids) -> dict[str, np.ndarray]:
        """Histograms of the objects ``object_ids``: modality -> (objects, bins) int64 counts, for every modality
        the encoder knows (all zero where an object, or the whole of ``tables``, lacks it)."""
        check_is_fitted(self, "modalities_")
        unknown = [m for m in tables if m not in self.kinds_]
        if unknown:
            raise DataError(f"unknown modality (the encoder knows {', '.join(map(repr, self.modalities_))})",
                            modality=unknown[0])
        ids = list(object_ids)
        out = {}
        for m in self.modalities_:
            rows = tables.get(m, {})
            if rows:
                d = self._dim(rows, m)
                if d != self.dims_[m]:
                    raise DataError(f"rows of {d} values, the encoder was fitted on {self.dims_[m]}", modality=m)
            if self.kinds_[m] == "codebook":
                out[m] = self.bof_.codebooks_[m].transform(self._vectors(rows, ids, self.dims_[m]))
            else:
                out[m] = self.quantile_[m].transform(self._measurements(m, rows, ids, self.dims_[m]))
        return out

    def fit_transform(self, tables, object_ids) -> dict[str, np.ndarray]:
        return self.fit(tables, object_ids).transform(tables, object_ids)

    # -- files -----------------------------------------------------------------------

    def save(self, path):
        """Write the fitted encoder to ``path`` (``.npz`` of plain arrays + JSON metadata), atomically."""
        import io
        import json

        from mhdp._version import __version__
        from mhdp.util import atomic_write_bytes

        check_is_fitted(self, "modalities_")
        arrays = dict(self.bof_.state_dict()) if self.bof_ is not None else {}
        q = [m for m in self.modalities_ if self.kinds_[m] == "quantile"]
        for i, m in enumerate(q):
            arrays[f"quantile_edges_{i}"] = self.quantile_[m].edges_
        meta = {"format": ENCODER_FORMAT, "format_version": ENCODER_VERSION, "mhdp_version": __version__,
                "modalities": [{"name": m, "kind": self.kinds_[m], "dim": int(self.dims_[m])} for m in self.modalities_],
                "quantile": q}
        buf = io.BytesIO()
        np.savez(buf, meta=np.array(json.dumps(meta)), **arrays)
        return atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path) -> "FeatureEncoder":
        """Read a file of :meth:`save` (``allow_pickle=False``); a :class:`~mhdp.errors.ModelFileError` naming the
        file for anything else."""
        import json
        from pathlib import Path

        path = Path(path)

        def bad(msg):
            raise ModelFileError(f"{path}: not an mhdp feature-encoder file ({msg})")

        if not path.exists():
            raise ModelFileError(f"{path}: no such feature-encoder file")
        check_archive_sizes(path, bad)  # declared sizes first: a crafted archive must not decompress to gigabytes
        try:
            with np.load(path, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except Exception as exc:  # a damaged or non-npz file, or one holding object arrays
            bad(f"{type(exc).__name__}: {exc}")
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except RecursionError:
            bad("its metadata nests too deeply")
        except (KeyError, ValueError) as exc:
            bad(f"no readable metadata ({exc})")
        if not isinstance(meta, dict) or meta.get("format") != ENCODER_FORMAT:
            bad("wrong format name")
        if meta.get("format_version") != ENCODER_VERSION:
            bad(f"format version {meta.get('format_version')!r} (this mhdp reads {ENCODER_VERSION})")
        mods = meta.get("modalities")
        if not isinstance(mods, list) or not mods or not all(
                isinstance(d, dict) and isinstance(d.get("name"), str) and d.get("kind") in ("codebook", "quantile")
                and is_int(d.get("dim")) and d["dim"] >= 1 for d in mods):
            bad("'modalities' must list {name, kind, dim} objects")
        enc = cls()
        try:  # the same check as a folder's names: a name is written as <name>.csv by mhdp bof transform
            enc.modalities_ = [check_modality_name(d["name"]) for d in mods]
        except InputError as exc:
            bad(str(exc))
        if len(set(enc.modalities_)) != len(enc.modalities_):
            bad("a modality is listed twice")
        enc.kinds_ = {d["name"]: d["kind"] for d in mods}
        enc.dims_ = {d["name"]: d["dim"] for d in mods}
        q = [m for m in enc.modalities_ if enc.kinds_[m] == "quantile"]
        if meta.get("quantile") != q:
            bad("'quantile' does not match the modalities")
        books = [m for m in enc.modalities_ if enc.kinds_[m] == "codebook"]
        try:
            enc.bof_ = BagOfFeatures.from_state_dict(arrays) if books else None
            enc.quantile_ = {m: QuantileBins.from_edges(arrays[f"quantile_edges_{i}"], allow_missing=True)
                             for i, m in enumerate(q)}
        except (KeyError, InputError, ModelFileError) as exc:
            bad(str(exc).strip("'\""))
        if books and enc.bof_.modalities_ != books:
            bad("the codebooks do not match the modalities")
        for m in books:
            if enc.bof_.codebooks_[m].n_features_in_ != enc.dims_[m]:
                bad(f"the codebook of {m!r} has vectors of {enc.bof_.codebooks_[m].n_features_in_} values, not "
                    f"{enc.dims_[m]}")
        for m in q:
            if enc.quantile_[m].n_variables_ != enc.dims_[m]:
                bad(f"the quantile bins of {m!r} have {enc.quantile_[m].n_variables_} variables, not {enc.dims_[m]}")
        expected = set(enc.bof_.state_dict()) if books else set()
        extra = set(arrays) - expected - {f"quantile_edges_{i}" for i in range(len(q))}
        if extra:
            bad(f"unknown array {sorted(extra)[0]!r}")
        return enc
