"""The online forward filter of a fitted completion recognizer (paper 002, Eq. 2-3): :class:`CompletionStream`,
one ``update`` per sample, and the Gaussian-mixture emission densities it (and the recognizer) evaluate,
:class:`MixtureEmissions`. See ``docs/learn/recognition.md``.
"""

from __future__ import annotations

import math

import numpy as np

from lapsim.errors import LapsimError

__all__ = ["CompletionStream", "MixtureEmissions"]

_LOG_2PI = math.log(2.0 * math.pi)


class MixtureEmissions:
    """Log emission densities ``log B_x(o)`` of Gaussian mixtures (raw units), vectorised over states."""

    def __init__(self, means: np.ndarray, covars: np.ndarray, weights: np.ndarray, covariance_type: str):
        self.S, self.M, self.D = means.shape
        self.covariance_type = covariance_type
        with np.errstate(divide="ignore"):
            logw = np.log(weights)  # (S, M); a zero weight gives -inf: that component never contributes
        k = self.S * self.M
        if covariance_type == "diag":
            iv = 1.0 / covars.reshape(k, self.D)
            mu = means.reshape(k, self.D)
            # -0.5 (o - mu)^T diag(iv) (o - mu) = -0.5 [iv . o^2 - 2 (iv mu) . o + iv . mu^2]
            self._A = np.concatenate([-0.5 * iv, iv * mu], axis=1)  # (K, 2D)
            self._c = (logw.reshape(k) - 0.5 * (self.D * _LOG_2PI + np.sum(np.log(covars.reshape(k, self.D)), axis=1))
                       - 0.5 * np.sum(iv * mu * mu, axis=1))
        else:
            chol = np.linalg.cholesky(covars.reshape(k, self.D, self.D))
            eye = np.broadcast_to(np.eye(self.D), chol.shape)
            self._Linv = np.linalg.solve(chol, eye)  # (K, D, D) lower-triangular inverse
            self._b = np.einsum("kij,kj->ki", self._Linv, means.reshape(k, self.D))
            log_det_half = np.sum(np.log(np.diagonal(chol, axis1=1, axis2=2)), axis=1)
            self._c = logw.reshape(k) - 0.5 * self.D * _LOG_2PI - log_det_half

    def one(self, o: np.ndarray) -> np.ndarray:
        """(S,) log densities of one observation (D,)."""
        if self.covariance_type == "diag":
            lp = self._c + self._A @ np.concatenate((o * o, o))
        else:
            y = self._Linv @ o - self._b
            lp = self._c - 0.5 * np.einsum("ki,ki->k", y, y)
        if self.M == 1:
            return lp
        lp = lp.reshape(self.S, self.M)
        if self.M == 2:
            return np.logaddexp(lp[:, 0], lp[:, 1])
        return np.logaddexp.reduce(lp, axis=1)

    def many(self, X: np.ndarray) -> np.ndarray:
        """(T, S) log densities of observations (T, D)."""
        if self.covariance_type == "diag":
            lp = self._c + np.concatenate((X * X, X), axis=1) @ self._A.T
        else:
            y = np.einsum("kij,tj->tki", self._Linv, X) - self._b
            lp = self._c - 0.5 * np.einsum("tki,tki->tk", y, y)
        lp = lp.reshape(X.shape[0], self.S, self.M)
        mx = lp.max(axis=2, keepdims=True)
        mx = np.where(np.isfinite(mx), mx, 0.0)
        return (mx[..., 0] + np.log(np.sum(np.exp(lp - mx), axis=2)))


class CompletionStream:
    """Online forward filter of a fitted :class:`CompletionRecognizer` (one ``update`` per sample).

    Attributes after each ``update``: ``theta`` (Eq. 2), ``theta_mean`` (mean over the last ``n_delta``
    samples, ``nan`` before ``n_delta`` samples), ``completed`` (Eq. 3 has held at least once; latched),
    ``completion_index`` (the sample index where it first held, or ``None``), ``n_seen``, ``log_likelihood``
    (sum of the log normalisers = log p(o_1..o_t)), ``posterior`` (a copy of the filtered state distribution).
    """

    def __init__(self, recognizer):
        recognizer._check_fitted()
        self._em = recognizer._emissions()
        self._start = recognizer.startprob_.copy()
        A = recognizer.transmat_
        S = A.shape[0]
        self._diag = np.diagonal(A).copy()
        self._sup = np.diagonal(A, offset=1).copy()
        self._banded = bool(np.all(np.triu(A, 2) == 0.0) and np.all(np.tril(A, -1) == 0.0))
        self._A = A.copy()
        self._S0 = int(recognizer.n_states_manual_)
        self._S = S
        self._D = int(recognizer.n_features_in_)
        self._n_delta = int(recognizer.n_delta_)
        self._beta = float(recognizer.beta)
        self.reset()

    def reset(self) -> None:
        """Forget every observation: the next ``update`` is the first sample of a new manual subtask."""
        self._alpha = None
        self._buf = np.zeros(self._n_delta)
        self._sum = 0.0
        self.n_seen = 0
        self.log_likelihood = 0.0
        self.theta = float("nan")
        self.theta_mean = float("nan")
        self.completed = False
        self.completion_index: int | None = None

    @property
    def posterior(self) -> np.ndarray:
        if self._alpha is None:
            return self._start.copy()
        return self._alpha.copy()

    def update(self, o) -> float:
        """Add one observation (D,) and return ``theta_t``."""
        o = np.asarray(o, dtype=np.float64)
        if o.shape != (self._D,):
            raise LapsimError(f"recognizer update: observation must have shape ({self._D},), got {o.shape}")
        if not np.isfinite(o).all():
            raise LapsimError("recognizer update: observation contains NaN or infinite values")
        logb = self._em.one(o)
        m = logb.max()
        if self._alpha is None:
            pred = self._start
        elif self._banded:
            pred = self._alpha * self._diag
            pred[1:] += self._alpha[:-1] * self._sup
        else:
            pred = self._alpha @ self._A
        a = pred * np.exp(logb - m)
        s = a.sum()
        if not s > 1e-300:  # every reachable state far below the best one: redo in log space
            with np.errstate(divide="ignore"):
                la = np.log(pred) + logb
            m = la.max()
            if not np.isfinite(m):
                raise LapsimError("recognizer update: the observation has zero probability under every reachable state")
            a = np.exp(la - m)
            s = a.sum()
        self._alpha = a / s
        self.log_likelihood += math.log(s) + m
        theta = float(self._alpha[self._S0:].sum())
        self.theta = theta
        # ring buffer of the last n_delta thetas (Eq. 3)
        slot = self.n_seen % self._n_delta
        if slot == 0 and self.n_seen:
            self._sum = float(self._buf.sum())  # refresh the running sum once per wrap (no drift)
        self._sum += theta - self._buf[slot]
        self._buf[slot] = theta
        self.n_seen += 1
        if self.n_seen >= self._n_delta:
            self.theta_mean = self._sum / self._n_delta
            if not self.completed and self.theta_mean > self._beta:
                self.completed = True
                self.completion_index = self.n_seen - 1
        return theta
