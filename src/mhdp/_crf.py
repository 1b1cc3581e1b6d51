"""Shared Chinese-restaurant-franchise primitives of the compiled samplers.

Private module, imported by :mod:`mhdp._gibbs` (the Gibbs sweep),
:mod:`mhdp._splitmerge` (the split-merge moves) and :mod:`mhdp._recognize`
(recognition of new objects): the kernels' random-number generator, the
bookkeeping of the dish (category) rows, and a categorical draw.

Generator: xoshiro256+ (Blackman & Vigna), seeded by splitmix64, several times
cheaper per draw than numba's ``np.random``; a kernel seeds it at entry
(:func:`_rng_seed`), so a seed gives the same chain bit for bit.

Dish rows: ``dish_list[:n_dishes[0]]`` lists the active rows and
``dish_pos`` a row's position in that list (-1 when free); ``dish_free`` is a
stack of the free rows, popped from ``n_free[0] - 1``, whose counts are all
zero (:func:`_reset_dish` zeroes a row when it is freed).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# xoshiro256+ (Blackman & Vigna), seeded by splitmix64: the training kernels' generator
_SM1 = np.uint64(0x9E3779B97F4A7C15)
_SM2 = np.uint64(0xBF58476D1CE4E5B9)
_SM3 = np.uint64(0x94D049BB133111EB)
_TWO_M53 = 1.0 / 9007199254740992.0


@njit(cache=True)
def _rng_seed(seed):
    """State (4 x uint64) of the generator for an integer seed."""
    s = np.empty(4, dtype=np.uint64)
    z = np.uint64(seed)
    for i in range(4):
        z = z + _SM1
        x = z
        x = (x ^ (x >> np.uint64(30))) * _SM2
        x = (x ^ (x >> np.uint64(27))) * _SM3
        s[i] = x ^ (x >> np.uint64(31))
    return s


@njit(cache=True)
def _rand(s):
    """Next uniform double in [0, 1) (53 random bits) from state ``s``."""
    s0 = s[0]
    s1 = s[1]
    s2 = s[2]
    s3 = s[3]
    r = s0 + s3
    t = s1 << np.uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = (s3 << np.uint64(45)) | (s3 >> np.uint64(19))
    s[0] = s0
    s[1] = s1
    s[2] = s2
    s[3] = s3
    return float(r >> np.uint64(11)) * _TWO_M53


@njit(cache=True)
def _remove_dish(k, dish_list, dish_pos, n_dishes, dish_free, n_free):
    p = dish_pos[k]
    last = dish_list[n_dishes[0] - 1]
    dish_list[p] = last
    dish_pos[last] = p
    n_dishes[0] -= 1
    dish_free[n_free[0]] = k
    n_free[0] += 1
    dish_pos[k] = -1


@njit(cache=True)
def _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free):
    """Return a free dish row, or -1 when the capacity is exhausted."""
    if n_free[0] == 0:
        return -1
    n_free[0] -= 1
    k = dish_free[n_free[0]]
    dish_list[n_dishes[0]] = k
    dish_pos[k] = n_dishes[0]
    n_dishes[0] += 1
    return k


@njit(cache=True)
def _reset_dish(k, dish_bin, dish_mod):
    for b in range(dish_bin.shape[1]):
        dish_bin[k, b] = 0.0
    for m in range(dish_mod.shape[1]):
        dish_mod[k, m] = 0.0


@njit(cache=True)
def _categorical(weights, n, u):
    """Index drawn in proportion to ``weights[:n]`` (non-negative) from the uniform ``u`` in [0, 1)."""
    total = 0.0
    for i in range(n):
        total += weights[i]
    target = u * total
    acc = 0.0
    for i in range(n):
        acc += weights[i]
        if acc > target:
            return i
    # Rounding: return the last positive entry.
    for i in range(n - 1, -1, -1):
        if weights[i] > 0.0:
            return i
    return n - 1
