"""Brute-force answers for tiny discrete HMMs, shared by the key-point HMM tests."""

from __future__ import annotations

import itertools

import numpy as np


def enumerate_paths(pi, A, B, seq, end_state):
    """P(O), the most likely state path and its probability, by enumerating every state sequence (tiny models
    only). Among equally likely paths the first in lexicographic order is kept (ties within 1e-12 in log);
    ``best`` is None when no path has positive probability (e.g. none ends in the last state)."""
    n = A.shape[0]
    total, best, best_p = 0.0, None, 0.0
    for path in itertools.product(range(n), repeat=len(seq)):
        if end_state and path[-1] != n - 1:
            continue
        p = pi[path[0]] * B[path[0], seq[0]]
        for t in range(1, len(seq)):
            p *= A[path[t - 1], path[t]] * B[path[t], seq[t]]
        total += p
        if p > 0 and (best is None or np.log(p) > np.log(best_p) + 1e-12):
            best, best_p = path, p
    return total, (None if best is None else np.array(best)), best_p
