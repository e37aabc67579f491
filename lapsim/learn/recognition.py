"""Completion recognition of a manual subtask (paper 002, section IV, Eq. 1-3).

Two left-right HMMs with Gaussian-mixture emissions (hmmlearn ``GMMHMM``, ``n_mix = 2`` in the paper) are
fitted: ``H0`` on the manual subtask segments and ``H1`` on the automated subtask segments that follow them.
The observations are, per sample, the Cartesian velocities and gripper of every arm: for each arm in turn
``[linear velocity (3), angular velocity (3), jaw (1)]`` -- 14-D for two arms (:func:`observations_from_demo`).

Initialisation (Padoy et al. 2009): the number of states of each HMM is ``round(mean training length /
samples_per_state)``, clipped to ``[1, max_states]`` and to the shortest training sequence (a left-right chain
without skips needs at least one sample per state); every training sequence is split evenly into as many
pieces as states, and each state's mixture is fitted (scikit-learn ``GaussianMixture``) to the samples of its
pieces; the transitions start at ``a_ii = 1 - S / mean length``. EM (hmmlearn) then refines transitions,
means, covariances and weights; the start distribution stays ``(1, 0, ..., 0)`` and the zeros of the
left-right transition matrix stay zero through EM.

Observations are standardised per dimension (training mean and standard deviation) for fitting, so that
hmmlearn's ``min_covar`` floor means the same for every unit; the fitted parameters are then mapped back to
the observations' own units: ``means_``, ``covars_`` describe raw observations and every log-likelihood
reported here is the density of the raw observations. A dimension that is constant in the training data
keeps scale 1 (it then has the same mean and floored variance in every state, so it cannot move the
posterior); if every dimension is constant there is nothing to recognise and ``fit`` raises LapsimError.

Concatenation: ``H`` has the ``S0`` states of ``H0`` followed by the ``S1`` states of ``H1``. In a left-right
chain without skips, entered in its first state, state ``i`` is occupied for a geometric number of samples
of mean ``1 / (1 - a_ii)``, so the expected number of samples spent in ``H0`` is ``sum_i 1 / (1 - a_ii)``.
The last state of ``H0`` (absorbing while ``H0`` is trained alone) gets the exit probability

    p = 1 / (D - sum_{i < S0-1} 1 / (1 - a_ii))     to the first state of H1, and a_{S0-1,S0-1} = 1 - p,

so that the expected time in ``H0`` equals ``D``, the mean length of the training manual segments. When
``D - sum_{i<S0-1} 1/(1 - a_ii) < 1`` no ``p <= 1`` reaches ``D``: ``p`` is clamped to 1 and
``exit_clamped_`` is set (``expected_manual_duration_`` gives the duration actually modelled).

theta_t (Eq. 2) is the filtered probability of being in a state of ``H1`` given ``o_1..o_t``; it is computed
by online forward filtering (:class:`CompletionStream`): the normalised forward vector is kept, and each new
sample costs one emission evaluation (vectorised, log space, log-sum-exp over the mixture) and one O(S)
banded prediction; nothing over the past is recomputed. The sum of the log normalisers is the
log-likelihood of the observations so far. Completion (Eq. 3): the mean of theta over the last
``n_delta = max(1, round(delta * rate))`` samples exceeds ``beta``; no decision is taken before ``n_delta``
samples have been seen.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.learn._persist import load_model, save_model

__all__ = [
    "CompletionRecognizer",
    "CompletionStream",
    "exit_probability",
    "observations_from_demo",
    "segment_pairs",
    "evaluate_recognition",
    "leave_one_out",
    "leave_one_out_demos",
]

MODEL_KIND = "completion_recognizer"
_LOG_2PI = math.log(2.0 * math.pi)
_COVARIANCE_TYPES = ("diag", "full")


# ------------------------------------------------------------------------------------------ demo adapters
def observations_from_demo(demo, arms: Sequence[int | str] | None = None) -> np.ndarray:
    """(T, 7 A) observations of a demonstration: per arm ``[tip_linvel (3), tip_angvel (3), jaw (1)]``.

    ``arms``: indices or names of the arms to use, in that order (default: all, in the set's order)."""
    lin = np.asarray(demo.tip_linvel, dtype=np.float64)
    ang = np.asarray(demo.tip_angvel, dtype=np.float64)
    jaw = np.asarray(demo.jaw, dtype=np.float64)
    if lin.ndim != 3 or ang.shape != lin.shape or jaw.shape != lin.shape[:2]:
        raise LapsimError(
            f"demonstration: fields 'tip_linvel' {lin.shape}, 'tip_angvel' {ang.shape}, 'jaw' {jaw.shape} do not agree"
        )
    idx = list(range(lin.shape[1])) if arms is None else [_arm_index(demo, a) for a in arms]
    for a in idx:
        if not 0 <= a < lin.shape[1]:
            raise LapsimError(f"demonstration: arm {a} does not exist (the demonstration has {lin.shape[1]} arms)")
    cols = [np.concatenate([lin[:, a], ang[:, a], jaw[:, a, None]], axis=1) for a in idx]
    return np.concatenate(cols, axis=1)


def _arm_index(demo, arm) -> int:
    """An arm given by index, or by name (``Demonstration.arms``)."""
    if isinstance(arm, str):
        names = tuple(getattr(demo, "arms", ()))
        if arm not in names:
            raise LapsimError(f"demonstration: unknown arm {arm!r} (arms: {', '.join(names) or 'unnamed'})")
        return names.index(arm)
    return int(arm)


def _default_subtask(demoset) -> int:
    auto = list(demoset.automatable)
    for s in range(len(auto) - 1):
        if not auto[s] and auto[s + 1]:
            return s
    raise LapsimError("demonstration set: no manual subtask is followed by an automatable one (field 'automatable')")


def segment_pairs(demoset, subtask: int | None = None, arms: Sequence[int | str] | None = None):
    """Cut a demonstration set into (manual segment, following automated segment) observation pairs.

    ``subtask``: the manual subtask index (default: the first manual subtask followed by an automatable one).
    In each demonstration the manual segment is the contiguous run of label ``subtask`` that ends where
    label ``subtask + 1`` first appears, the automated segment the contiguous run of ``subtask + 1`` that
    starts there. Returns ``(manual list, automated list, subtask)``.
    """
    s = _default_subtask(demoset) if subtask is None else int(subtask)
    auto = list(demoset.automatable)
    if not 0 <= s < len(auto) - 1:
        raise LapsimError(f"demonstration set: subtask {s} has no following subtask (the set has {len(auto)})")
    if auto[s] or not auto[s + 1]:
        raise LapsimError(
            f"demonstration set: subtask {s} must be manual and subtask {s + 1} automatable (field 'automatable')"
        )
    manual, automated = [], []
    for k, d in enumerate(demoset.demos):
        obs = observations_from_demo(d, arms)
        label = np.asarray(d.label)
        nxt = np.flatnonzero(label == s + 1)
        if nxt.size == 0:
            raise LapsimError(f"demonstration {k}: subtask {s + 1} is missing (field 'label')")
        b = int(nxt[0])
        if b == 0 or label[b - 1] != s:
            raise LapsimError(
                f"demonstration {k}: subtask {s + 1} does not directly follow subtask {s} (field 'label')"
            )
        a = b
        while a > 0 and label[a - 1] == s:
            a -= 1
        e = b
        while e < label.size and label[e] == s + 1:
            e += 1
        manual.append(obs[a:b])
        automated.append(obs[b:e])
    return manual, automated, s


# ------------------------------------------------------------------------------------------- input checks
def _check_sequences(seqs, name: str, n_features: int | None = None) -> list[np.ndarray]:
    if isinstance(seqs, np.ndarray) and seqs.ndim == 2:
        raise LapsimError(f"{name}: expected a sequence of (T_k, D) arrays, got one 2-D array; wrap it in a list")
    try:
        items = list(seqs)
    except TypeError:
        raise LapsimError(f"{name}: expected a sequence of (T_k, D) arrays") from None
    out = []
    for k, x in enumerate(items):
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise LapsimError(f"{name}[{k}]: not a numeric array") from None
        if a.ndim != 2 or a.shape[0] < 1:
            raise LapsimError(f"{name}[{k}]: expected shape (T, D) with T >= 1, got {a.shape}")
        if n_features is None:
            n_features = a.shape[1]
        elif a.shape[1] != n_features:
            raise LapsimError(f"{name}[{k}]: has {a.shape[1]} dimensions, expected {n_features}")
        if not np.all(np.isfinite(a)):
            bad = int(np.count_nonzero(~np.all(np.isfinite(a), axis=1)))
            raise LapsimError(
                f"{name}[{k}]: {bad} sample(s) contain NaN or infinite values; interpolate or drop them first"
            )
        out.append(a)
    return out


# ------------------------------------------------------------------------------------ emission evaluator
class _Emissions:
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


_GMMHMM_CLASS = None


def _gmmhmm_class():
    """hmmlearn's GMMHMM whose ``_init`` only sets the feature count and priors.

    With ``init_params=""`` hmmlearn 0.3 still runs a k-means over all data (n_init=10, one per state) inside
    ``_init`` and then discards it; our parameters are set beforehand from the even split, so that work is
    skipped here. Everything else (EM, scoring) is hmmlearn's.
    """
    global _GMMHMM_CLASS
    if _GMMHMM_CLASS is None:
        from hmmlearn.hmm import GMMHMM

        class _PresetGMMHMM(GMMHMM):
            def _init(self, X, lengths=None):
                self._check_and_set_n_features(X)
                self._init_covar_priors()
                self._fix_priors_shape()

        _GMMHMM_CLASS = _PresetGMMHMM
    return _GMMHMM_CLASS


def exit_probability(stay, duration: float) -> tuple[float, bool, float]:
    """Exit probability of the last state of a left-right chain (no skips) entered in its first state, so
    that the expected number of samples spent in the chain equals ``duration``.

    ``stay`` (S,): the self-transition probabilities ``a_ii`` (the last one is replaced). State ``i`` lasts
    a geometric number of samples of mean ``1 / (1 - a_ii)``; the last state, left with probability ``p``,
    lasts ``1 / p`` on average: ``p = 1 / (duration - sum_{i<S-1} 1 / (1 - a_ii))``. Where that is not a
    probability (the other states already last ``duration - 1`` samples or more) ``p = 1`` (clamped).
    Returns ``(p, clamped, expected duration with this p)``.
    """
    a = np.asarray(stay, dtype=np.float64)
    e_rest = float(np.sum(1.0 / np.maximum(1.0 - a[:-1], 1e-12)))
    room = float(duration) - e_rest
    if room >= 1.0:
        return 1.0 / room, False, float(duration)
    return 1.0, True, e_rest + 1.0


# ---------------------------------------------------------------------------------------- online filter
class CompletionStream:
    """Online forward filter of a fitted :class:`CompletionRecognizer` (one ``update`` per sample).

    Attributes after each ``update``: ``theta`` (Eq. 2), ``theta_mean`` (mean over the last ``n_delta``
    samples, ``nan`` before ``n_delta`` samples), ``completed`` (Eq. 3 has held at least once; latched),
    ``completion_index`` (the sample index where it first held, or ``None``), ``n_seen``, ``log_likelihood``
    (sum of the log normalisers = log p(o_1..o_t)), ``posterior`` (a copy of the filtered state distribution).
    """

    def __init__(self, recognizer: "CompletionRecognizer"):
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
        self._D = int(recognizer.n_features_)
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


# ------------------------------------------------------------------------------------------- estimator
class CompletionRecognizer:
    """Recognizer of the completion of a manual subtask (concatenated left-right GMM-HMMs, Eq. 1-3).

    Parameters
    ----------
    n_states_manual, n_states_auto : states of H0 / H1; ``None``: ``round(mean length / samples_per_state)``
        clipped to ``[1, max_states]`` and to the shortest training sequence of that subtask.
    n_mix : Gaussians per state (the paper: 2).
    delta : averaging window of Eq. 3 in seconds (the paper: 1 s).
    beta : decision threshold of Eq. 3, ``0 < beta < 1`` (the paper: 0.9).
    rate : sampling rate (Hz); taken from the set when fitting a demonstration set, required for arrays.
    samples_per_state, max_states : the state-count rule above.
    covariance_type : ``"diag"`` or ``"full"`` mixture covariances.
    min_covar : hmmlearn's variance floor, in standardised units.
    n_iter, tol : EM iterations and convergence threshold (hmmlearn).
    random_state : seed of the mixture initialisation (an int; every random choice is seeded).
    subtask, arms : which manual subtask and which arms to use when fitting a demonstration set.

    Fitted attributes
    -----------------
    n_states_manual_, n_states_auto_, n_states_, n_features_, gamma_ (S,) the indicator of Eq. 1,
    startprob_ (S,), transmat_ (S, S), means_ (S, n_mix, D), covars_ ((S, n_mix, D) or (S, n_mix, D, D)),
    weights_ (S, n_mix) -- the concatenated HMM in raw observation units; obs_mean_, obs_scale_ (D,) the
    standardisation used for fitting; constant_dims_ (indices); manual_duration_ (mean manual length, samples),
    exit_prob_, exit_clamped_, expected_manual_duration_ (samples), n_delta_ (samples), rate_,
    log_likelihood_manual_, log_likelihood_auto_ (hmmlearn's training scores, standardised units).
    """

    model_kind = MODEL_KIND

    def __init__(self, n_states_manual: int | None = None, n_states_auto: int | None = None, n_mix: int = 2,
                 delta: float = 1.0, beta: float = 0.9, rate: float | None = None, samples_per_state: float = 10.0,
                 max_states: int = 40, covariance_type: str = "diag", min_covar: float = 1e-3, n_iter: int = 20,
                 tol: float = 1e-2, random_state: int = 0, subtask: int | None = None,
                 arms: Sequence[int | str] | None = None):
        self.n_states_manual = n_states_manual
        self.n_states_auto = n_states_auto
        self.n_mix = n_mix
        self.delta = delta
        self.beta = beta
        self.rate = rate
        self.samples_per_state = samples_per_state
        self.max_states = max_states
        self.covariance_type = covariance_type
        self.min_covar = min_covar
        self.n_iter = n_iter
        self.tol = tol
        self.random_state = random_state
        self.subtask = subtask
        self.arms = arms

    # ----------------------------------------------------------------------------------------- params
    def get_params(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in (
            "n_states_manual", "n_states_auto", "n_mix", "delta", "beta", "rate", "samples_per_state", "max_states",
            "covariance_type", "min_covar", "n_iter", "tol", "random_state", "subtask", "arms")}

    def _validate_params(self) -> None:
        def _int(name, lo):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise LapsimError(f"CompletionRecognizer: {name} must be an integer >= {lo}, got {v!r}")
        _int("n_mix", 1)
        _int("max_states", 1)
        _int("n_iter", 0)
        for name in ("n_states_manual", "n_states_auto"):
            if getattr(self, name) is not None:
                _int(name, 1)
        if not (isinstance(self.beta, (int, float)) and 0.0 < self.beta < 1.0):
            raise LapsimError(f"CompletionRecognizer: beta must be in (0, 1), got {self.beta!r}")
        if not (isinstance(self.delta, (int, float)) and math.isfinite(self.delta) and self.delta > 0):
            raise LapsimError(f"CompletionRecognizer: delta must be a positive number of seconds, got {self.delta!r}")
        if not (self.samples_per_state > 0):
            raise LapsimError(
                f"CompletionRecognizer: samples_per_state must be positive, got {self.samples_per_state!r}"
            )
        if self.covariance_type not in _COVARIANCE_TYPES:
            raise LapsimError(
                f"CompletionRecognizer: covariance_type must be one of {_COVARIANCE_TYPES}, got {self.covariance_type!r}"
            )
        if not (self.min_covar > 0):
            raise LapsimError(f"CompletionRecognizer: min_covar must be positive, got {self.min_covar!r}")
        if self.random_state is not None and not isinstance(self.random_state, (int, np.integer)):
            raise LapsimError("CompletionRecognizer: random_state must be an integer seed")

    # -------------------------------------------------------------------------------------------- fit
    def _n_states(self, given, seqs, which: str) -> int:
        lengths = [s.shape[0] for s in seqs]
        shortest = min(lengths)
        if given is None:
            n = int(round(float(np.mean(lengths)) / float(self.samples_per_state)))
            return max(1, min(n, int(self.max_states), shortest))
        if given > shortest:
            raise LapsimError(
                f"CompletionRecognizer: n_states_{which}={given} exceeds the shortest {which} training sequence "
                f"({shortest} samples); a left-right chain needs at least one sample per state"
            )
        return int(given)

    def _fit_one(self, seqs: list[np.ndarray], n_states: int, which: str):
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.mixture import GaussianMixture

        D = seqs[0].shape[1]
        M = int(self.n_mix)
        pools = [[] for _ in range(n_states)]
        for x in seqs:
            for s, piece in enumerate(np.array_split(x, n_states)):
                pools[s].append(piece)
        means = np.empty((n_states, M, D))
        weights = np.empty((n_states, M))
        covars = np.empty((n_states, M, D) if self.covariance_type == "diag" else (n_states, M, D, D))
        for s in range(n_states):
            pts = np.concatenate(pools[s])
            if pts.shape[0] < M:
                raise LapsimError(
                    f"CompletionRecognizer: state {s} of the {which} HMM has {pts.shape[0]} training samples, "
                    f"fewer than n_mix={M}; use fewer states (n_states_{which}) or more demonstrations"
                )
            gm = GaussianMixture(n_components=M, covariance_type=self.covariance_type, reg_covar=float(self.min_covar),
                                 random_state=self.random_state, max_iter=50, init_params="k-means++")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                gm.fit(pts)
            means[s], weights[s], covars[s] = gm.means_, gm.weights_, gm.covariances_
        lengths = np.array([x.shape[0] for x in seqs])
        stay = float(np.clip(1.0 - n_states / lengths.mean(), 0.0, 0.999))
        trans = np.zeros((n_states, n_states))
        for s in range(n_states - 1):
            trans[s, s], trans[s, s + 1] = stay, 1.0 - stay
        trans[-1, -1] = 1.0
        start = np.zeros(n_states)
        start[0] = 1.0
        # Dirichlet prior: a pseudo-count of 1e-6 on the allowed (left-right) transitions only, so that a state
        # left after exactly one sample in every sequence keeps a valid row; forbidden entries stay exactly 0
        prior = 1.0 + 1e-6 * (trans > 0)
        model = _gmmhmm_class()(n_components=n_states, n_mix=M, covariance_type=self.covariance_type,
                       transmat_prior=prior,
                       min_covar=float(self.min_covar), random_state=self.random_state, n_iter=int(self.n_iter),
                       tol=float(self.tol), params="tmcw", init_params="")
        model.startprob_, model.transmat_ = start, trans
        model.means_, model.covars_, model.weights_ = means, covars, weights
        X = np.concatenate(seqs)
        mc = float(self.min_covar)

        def floor_variances():
            # hmmlearn's diag/full M-step does not floor the variances: a state whose samples are (nearly)
            # equal in one dimension can end with a zero variance, and the next E-step with NaN; floor at
            # min_covar (standardised units) after every iteration
            if self.covariance_type == "diag":
                model.covars_ = np.maximum(model.covars_, mc)
            else:
                cov = np.array(model.covars_)
                lam = np.linalg.eigvalsh(cov)[..., 0]
                add = np.maximum(mc - lam, 0.0)
                model.covars_ = cov + add[..., None, None] * np.eye(D)

        # EM one iteration at a time (hmmlearn resumes from the current parameters: init_params=""), so that
        # the variances are floored between iterations; a step that breaks the parameters is undone and EM stops
        model.n_iter = 1
        prev_ll = -np.inf
        for _ in range(int(self.n_iter)):
            saved = (model.startprob_.copy(), model.transmat_.copy(), model.means_.copy(), model.covars_.copy(),
                     model.weights_.copy())
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", ConvergenceWarning)
                    warnings.simplefilter("ignore", RuntimeWarning)
                    model.fit(X, lengths)
                floor_variances()
                ok = all(np.all(np.isfinite(a)) for a in (model.startprob_, model.transmat_, model.means_,
                                                          model.covars_, model.weights_))
            except ValueError:
                ok = False
            if not ok:
                model.startprob_, model.transmat_, model.means_, model.covars_, model.weights_ = saved
                break
            ll_now = float(model.score(X, lengths))
            if abs(ll_now - prev_ll) < float(self.tol):
                break
            prev_ll = ll_now
        floor_variances()
        ll = float(model.score(X, lengths))
        if not np.isfinite(ll) or not np.all(np.isfinite(model.means_)) or not np.all(np.isfinite(model.covars_)):
            raise LapsimError(f"CompletionRecognizer: EM on the {which} HMM diverged (non-finite parameters)")
        return model, ll

    def fit(self, X, Y=None) -> "CompletionRecognizer":
        """Fit on a demonstration set, or on ``X`` = manual segments and ``Y`` = the automated segments
        following them (sequences of (T_k, D) observation arrays, same D)."""
        self._validate_params()
        rate = self.rate
        if hasattr(X, "demos"):
            manual, automated, s = segment_pairs(X, self.subtask, self.arms)
            rate = float(X.rate) if rate is None else float(rate)
            self.subtask_ = s
        else:
            if Y is None:
                raise LapsimError("CompletionRecognizer.fit: give the manual segments X and the automated segments Y")
            manual, automated = X, Y
            self.subtask_ = self.subtask
        if rate is None or not (float(rate) > 0 and math.isfinite(float(rate))):
            raise LapsimError("CompletionRecognizer: rate (Hz) is needed to turn delta (s) into samples; pass rate=")
        manual = _check_sequences(manual, "manual segments")
        automated = _check_sequences(automated, "automated segments", manual[0].shape[1] if manual else None)
        if len(manual) < 2 or len(automated) < 2:
            raise LapsimError(
                f"CompletionRecognizer: needs at least 2 training sequences of each subtask, got {len(manual)} manual "
                f"and {len(automated)} automated"
            )
        D = manual[0].shape[1]
        allx = np.concatenate(manual + automated)
        mu = allx.mean(axis=0)
        sd = allx.std(axis=0)
        spread = np.maximum(np.abs(mu), 1.0) * 1e-12
        constant = np.flatnonzero(sd <= spread)
        if constant.size == D:
            raise LapsimError(
                "CompletionRecognizer: every observation dimension is constant in the training data; nothing to recognise"
            )
        sd = np.where(sd <= spread, 1.0, sd)
        z_manual = [(x - mu) / sd for x in manual]
        z_auto = [(x - mu) / sd for x in automated]
        S0 = self._n_states(self.n_states_manual, z_manual, "manual")
        S1 = self._n_states(self.n_states_auto, z_auto, "auto")
        # EM runs on the informative dimensions only (a constant one would collapse a variance to zero inside
        # hmmlearn's iterations); afterwards each constant dimension gets the same unit Gaussian in every state,
        # so it adds the same term to every state's log density and cannot move theta
        active = np.setdiff1d(np.arange(D), constant)
        h0, ll0 = self._fit_one([z[:, active] for z in z_manual], S0, "manual")
        h1, ll1 = self._fit_one([z[:, active] for z in z_auto], S1, "auto")
        if constant.size:
            for h in (h0, h1):
                n_s, n_m = h.means_.shape[:2]
                means_full = np.zeros((n_s, n_m, D))
                means_full[..., active] = h.means_
                if self.covariance_type == "diag":
                    cov_full = np.ones((n_s, n_m, D))
                    cov_full[..., active] = h.covars_
                else:
                    cov_full = np.broadcast_to(np.eye(D), (n_s, n_m, D, D)).copy()
                    cov_full[np.ix_(range(n_s), range(n_m), active, active)] = h.covars_
                h.means_full_, h.covars_full_ = means_full, cov_full
        else:
            for h in (h0, h1):
                h.means_full_, h.covars_full_ = np.asarray(h.means_), np.asarray(h.covars_)

        A0 = np.asarray(h0.transmat_, dtype=np.float64)
        A1 = np.asarray(h1.transmat_, dtype=np.float64)
        D_mean = float(np.mean([x.shape[0] for x in manual]))
        p_exit, clamped, expected = exit_probability(np.diagonal(A0), D_mean)
        S = S0 + S1
        A = np.zeros((S, S))
        A[:S0, :S0] = A0
        A[S0:, S0:] = A1
        A[S0 - 1, S0 - 1] = 1.0 - p_exit
        A[S0 - 1, S0] = p_exit
        A /= A.sum(axis=1, keepdims=True)
        start = np.zeros(S)
        start[:S0] = h0.startprob_

        # back to raw observation units
        means = np.concatenate([h0.means_full_, h1.means_full_]) * sd + mu
        if self.covariance_type == "diag":
            covars = np.concatenate([h0.covars_full_, h1.covars_full_]) * (sd * sd)
        else:
            covars = np.concatenate([h0.covars_full_, h1.covars_full_]) * np.outer(sd, sd)
        weights = np.concatenate([h0.weights_, h1.weights_])

        self.n_states_manual_, self.n_states_auto_, self.n_states_ = S0, S1, S
        self.n_features_ = D
        self.gamma_ = np.concatenate([np.zeros(S0), np.ones(S1)])
        self.startprob_, self.transmat_ = start, A
        self.means_, self.covars_, self.weights_ = means, covars, weights
        self.obs_mean_, self.obs_scale_ = mu, sd
        self.constant_dims_ = [int(i) for i in constant]
        self.manual_duration_ = D_mean
        self.auto_duration_ = float(np.mean([x.shape[0] for x in automated]))
        self.exit_prob_, self.exit_clamped_ = float(p_exit), bool(clamped)
        self.expected_manual_duration_ = expected
        self.rate_ = float(rate)
        self.n_delta_ = max(1, int(round(float(self.delta) * self.rate_)))
        self.log_likelihood_manual_, self.log_likelihood_auto_ = ll0, ll1
        self.n_train_ = len(manual)
        self._stream = None
        return self

    # ------------------------------------------------------------------------------------- inference
    def _check_fitted(self) -> None:
        if not hasattr(self, "transmat_"):
            raise LapsimError("CompletionRecognizer: not fitted yet; call fit(...) or load(...) first")

    def _emissions(self) -> _Emissions:
        return _Emissions(self.means_, self.covars_, self.weights_, self.covariance_type)

    def _check_obs(self, observations) -> np.ndarray:
        self._check_fitted()
        return _check_sequences([observations], "observations", self.n_features_)[0]

    def stream(self) -> CompletionStream:
        """A fresh online filter (its own state; several may run side by side)."""
        return CompletionStream(self)

    def reset(self) -> None:
        """Start the recognizer's own stream over (see :meth:`update`)."""
        self._check_fitted()
        self._stream = CompletionStream(self)

    def update(self, o) -> float:
        """One sample into the recognizer's own stream; returns theta_t. ``completed`` etc. on :attr:`state`."""
        if getattr(self, "_stream", None) is None:
            self.reset()
        return self._stream.update(o)

    @property
    def state(self) -> CompletionStream:
        if getattr(self, "_stream", None) is None:
            self.reset()
        return self._stream

    def emission_log_likelihood(self, observations) -> np.ndarray:
        """(T, S) ``log B_x(o_t)`` in raw units."""
        return self._emissions().many(self._check_obs(observations))

    def forward(self, observations) -> tuple[np.ndarray, float]:
        """Filtered state posteriors ``P(X_t | o_1..t)`` (T, S) and the log-likelihood, in one pass."""
        X = self._check_obs(observations)
        logb = self._emissions().many(X)
        T, S = logb.shape
        A = self.transmat_
        post = np.empty((T, S))
        alpha = self.startprob_
        ll = 0.0
        for t in range(T):
            pred = alpha if t == 0 else alpha @ A
            with np.errstate(divide="ignore"):
                la = np.log(pred) + logb[t]
            m = la.max()
            if not np.isfinite(m):
                raise LapsimError(f"observations: sample {t} has zero probability under every reachable state")
            a = np.exp(la - m)
            s = a.sum()
            alpha = a / s
            ll += math.log(s) + m
            post[t] = alpha
        return post, ll

    def score(self, observations) -> float:
        """log p(o_1..o_T) under the concatenated HMM (raw units)."""
        return self.forward(observations)[1]

    def theta(self, observations) -> np.ndarray:
        """theta_t of Eq. 2 for every sample of a sequence (T,) (batch; same numbers as the stream)."""
        post, _ = self.forward(observations)
        return post @ self.gamma_

    def theta_mean(self, observations) -> np.ndarray:
        """Mean of theta over the last ``n_delta_`` samples (T,); ``nan`` for the first ``n_delta_ - 1``."""
        th = self.theta(observations)
        n = self.n_delta_
        c = np.concatenate([[0.0], np.cumsum(th)])
        out = np.full(th.shape, np.nan)
        if th.size >= n:
            out[n - 1:] = (c[n:] - c[:-n]) / n
        return out

    def predict(self, observations) -> np.ndarray:
        """(T,) bool: whether the completion condition of Eq. 3 holds at each sample (not latched)."""
        return np.nan_to_num(self.theta_mean(observations), nan=-1.0) > self.beta

    def detect(self, observations) -> int | None:
        """Index of the first sample where completion (Eq. 3) holds, or ``None``."""
        hit = np.flatnonzero(self.predict(observations))
        return int(hit[0]) if hit.size else None

    # ---------------------------------------------------------------------------------- persistence
    def save(self, path: str | Path) -> Path:
        self._check_fitted()
        arrays = {"startprob": self.startprob_, "transmat": self.transmat_, "means": self.means_,
                  "covars": self.covars_, "weights": self.weights_, "obs_mean": self.obs_mean_,
                  "obs_scale": self.obs_scale_}
        params = self.get_params()
        params["arms"] = None if self.arms is None else [a if isinstance(a, str) else int(a) for a in self.arms]
        meta = {"params": params, "n_states_manual": self.n_states_manual_, "n_states_auto": self.n_states_auto_,
                "rate": self.rate_, "manual_duration": self.manual_duration_, "auto_duration": self.auto_duration_,
                "exit_prob": self.exit_prob_, "exit_clamped": self.exit_clamped_,
                "expected_manual_duration": self.expected_manual_duration_, "constant_dims": self.constant_dims_,
                "log_likelihood_manual": self.log_likelihood_manual_, "log_likelihood_auto": self.log_likelihood_auto_,
                "n_train": self.n_train_, "subtask": self.subtask_}
        return save_model(path, MODEL_KIND, arrays, meta)

    @classmethod
    def load(cls, path: str | Path) -> "CompletionRecognizer":
        arrays, meta, _ = load_model(path, MODEL_KIND)
        try:
            obj = cls(**meta["params"])
            obj._validate_params()
            obj.startprob_ = np.asarray(arrays["startprob"], dtype=np.float64)
            obj.transmat_ = np.asarray(arrays["transmat"], dtype=np.float64)
            obj.means_ = np.asarray(arrays["means"], dtype=np.float64)
            obj.covars_ = np.asarray(arrays["covars"], dtype=np.float64)
            obj.weights_ = np.asarray(arrays["weights"], dtype=np.float64)
            obj.obs_mean_ = np.asarray(arrays["obs_mean"], dtype=np.float64)
            obj.obs_scale_ = np.asarray(arrays["obs_scale"], dtype=np.float64)
            S0, S1 = int(meta["n_states_manual"]), int(meta["n_states_auto"])
            obj.rate_ = float(meta["rate"])
            obj.manual_duration_ = float(meta["manual_duration"])
            obj.auto_duration_ = float(meta["auto_duration"])
            obj.exit_prob_ = float(meta["exit_prob"])
            obj.exit_clamped_ = bool(meta["exit_clamped"])
            obj.expected_manual_duration_ = float(meta["expected_manual_duration"])
            obj.constant_dims_ = [int(i) for i in meta["constant_dims"]]
            obj.log_likelihood_manual_ = float(meta["log_likelihood_manual"])
            obj.log_likelihood_auto_ = float(meta["log_likelihood_auto"])
            obj.n_train_ = int(meta["n_train"])
            obj.subtask_ = meta["subtask"]
        except KeyError as exc:
            raise LapsimError(f"{path}: recognizer model lacks the field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise LapsimError(f"{path}: recognizer model has a bad field ({exc})") from None
        S = S0 + S1
        M = int(obj.n_mix)
        if obj.means_.ndim != 3 or obj.means_.shape[:2] != (S, M):
            raise LapsimError(f"{path}: field 'means' has shape {obj.means_.shape}, expected ({S}, {M}, D)")
        D = obj.means_.shape[2]
        want_cov = (S, M, D) if obj.covariance_type == "diag" else (S, M, D, D)
        checks = {"startprob": (obj.startprob_, (S,)), "transmat": (obj.transmat_, (S, S)),
                  "weights": (obj.weights_, (S, M)), "covars": (obj.covars_, want_cov),
                  "obs_mean": (obj.obs_mean_, (D,)), "obs_scale": (obj.obs_scale_, (D,))}
        for name, (arr, shape) in checks.items():
            if arr.shape != shape:
                raise LapsimError(f"{path}: field {name!r} has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise LapsimError(f"{path}: field {name!r} contains NaN or infinite values")
        if np.any(obj.transmat_ < 0) or not np.allclose(obj.transmat_.sum(axis=1), 1.0, atol=1e-8):
            raise LapsimError(f"{path}: field 'transmat' is not a stochastic matrix")
        obj.n_states_manual_, obj.n_states_auto_, obj.n_states_ = S0, S1, S
        obj.n_features_ = D
        obj.gamma_ = np.concatenate([np.zeros(S0), np.ones(S1)])
        obj.n_delta_ = max(1, int(round(float(obj.delta) * obj.rate_)))
        obj._stream = None
        return obj


# --------------------------------------------------------------------------------------------- metrics
def evaluate_recognition(recognizer: CompletionRecognizer, manual, automated, tolerance: float = 0.5) -> dict:
    """Detection on each test pair (manual segment followed by its automated segment).

    The stream starts at the first manual sample; the labelled boundary is the first automated sample
    (index ``len(manual)``). ``delay = (detection index - boundary) / rate`` in seconds. A detection more than
    ``tolerance`` seconds before the boundary is a false trigger; no detection at all is a missed trigger.
    ``mean_delay``/``max_delay`` are over the detections that are neither (``nan`` when there is none).
    """
    recognizer._check_fitted()
    man = _check_sequences(manual, "manual segments", recognizer.n_features_)
    aut = _check_sequences(automated, "automated segments", recognizer.n_features_)
    if len(man) != len(aut):
        raise LapsimError(f"evaluate_recognition: {len(man)} manual segments but {len(aut)} automated segments")
    rows = []
    for k, (xm, xa) in enumerate(zip(man, aut)):
        idx = recognizer.detect(np.concatenate([xm, xa]))
        boundary = xm.shape[0]
        if idx is None:
            rows.append({"index": k, "detected": None, "boundary": boundary, "delay": None, "outcome": "missed"})
            continue
        delay = (idx - boundary) / recognizer.rate_
        outcome = "false" if delay < -tolerance else "ok"
        rows.append({"index": k, "detected": int(idx), "boundary": boundary, "delay": float(delay), "outcome": outcome})
    return _summarise(rows, tolerance)


def _summarise(rows: list[dict], tolerance: float) -> dict:
    ok = [r["delay"] for r in rows if r["outcome"] == "ok"]
    return {
        "n": len(rows),
        "n_ok": len(ok),
        "n_false": sum(r["outcome"] == "false" for r in rows),
        "n_missed": sum(r["outcome"] == "missed" for r in rows),
        "mean_delay": float(np.mean(ok)) if ok else float("nan"),
        "max_delay": float(np.max(ok)) if ok else float("nan"),
        "tolerance": float(tolerance),
        "per_sequence": rows,
    }


def leave_one_out(manual, automated, tolerance: float = 0.5, **params) -> dict:
    """Leave-one-out: for each pair k, fit a recognizer (``params``, ``rate`` required) on the others and
    detect on pair k. Returns the summary of :func:`evaluate_recognition` over all folds."""
    man = _check_sequences(manual, "manual segments")
    aut = _check_sequences(automated, "automated segments", man[0].shape[1] if man else None)
    if len(man) != len(aut):
        raise LapsimError(f"leave_one_out: {len(man)} manual segments but {len(aut)} automated segments")
    if len(man) < 3:
        raise LapsimError(f"leave_one_out: needs at least 3 sequence pairs (2 to train on), got {len(man)}")
    rows = []
    for k in range(len(man)):
        train = [i for i in range(len(man)) if i != k]
        rec = CompletionRecognizer(**params).fit([man[i] for i in train], [aut[i] for i in train])
        row = evaluate_recognition(rec, [man[k]], [aut[k]], tolerance)["per_sequence"][0]
        row["index"] = k
        rows.append(row)
    return _summarise(rows, tolerance)


def leave_one_out_demos(demoset, subtask: int | None = None, arms: Sequence[int | str] | None = None,
                        tolerance: float = 0.5, **params) -> dict:
    """:func:`leave_one_out` on the (manual, automated) pairs of a demonstration set (its rate by default)."""
    manual, automated, s = segment_pairs(demoset, subtask, arms)
    params.setdefault("rate", float(demoset.rate))
    out = leave_one_out(manual, automated, tolerance, **params)
    out["subtask"] = s
    return out
