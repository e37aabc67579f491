"""Completion recognition of a manual subtask (paper 002, section IV, Eq. 1-3): :class:`CompletionRecognizer`,
two left-right GMM-HMMs (manual ``H0``, automated ``H1``) concatenated with the exit probability that keeps
the expected manual duration. Its online filter is :mod:`lapsim.learn.completion_stream`, its evaluation
:mod:`lapsim.learn.recognition_eval`; the initialisation, the units and the concatenation are described in
``docs/learn/recognition.md``.
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.learn.adapters import segment_pairs
from lapsim.learn.base import Estimator, arm_list, integer, options, real
from lapsim.learn.completion_stream import CompletionStream, MixtureEmissions
from lapsim.learn.sequences import check_sequences

__all__ = ["CompletionRecognizer", "exit_probability"]

MODEL_KIND = "completion_recognizer"
_COVARIANCE_TYPES = ("diag", "full")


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


class CompletionRecognizer(Estimator):
    """Recognizer of the completion of a manual subtask (concatenated left-right GMM-HMMs, Eq. 1-3).

    Parameters
    ----------
    n_states_manual, n_states_auto : states of H0 / H1; ``None``: ``round(mean length / samples_per_state)``
        clipped to ``[1, max_states]`` and to the shortest training sequence of that subtask.
    n_mix : Gaussians per state (the paper: 2).
    delta : averaging window of Eq. 3 in seconds (the paper: 1 s).
    beta : decision threshold of Eq. 3, ``0 < beta < 1`` (the paper: 0.9).
    rate : sampling rate (Hz); required for arrays (``fit_demoset``: the set's rate when None).
    samples_per_state, max_states : the state-count rule above.
    covariance_type : ``"diag"`` or ``"full"`` mixture covariances.
    min_covar : hmmlearn's variance floor, in standardised units.
    n_iter, tol : EM iterations and convergence threshold (hmmlearn).
    random_state : seed of the mixture initialisation (an int; every random choice is seeded).
    subtask, arms : which manual subtask and which arms ``fit_demoset`` uses (:func:`lapsim.learn.adapters.segment_pairs`).

    Fitted attributes
    -----------------
    n_states_manual_, n_states_auto_, n_states_, n_features_in_, gamma_ (S,) the indicator of Eq. 1,
    startprob_ (S,), transmat_ (S, S), means_ (S, n_mix, D), covars_ ((S, n_mix, D) or (S, n_mix, D, D)),
    weights_ (S, n_mix) -- the concatenated HMM in raw observation units; obs_mean_, obs_scale_ (D,) the
    standardisation used for fitting; constant_dims_ (indices); manual_duration_ (mean manual length, samples),
    exit_prob_, exit_clamped_, expected_manual_duration_ (samples), n_delta_ (samples), rate_,
    log_likelihood_manual_, log_likelihood_auto_ (hmmlearn's training scores, standardised units).
    """

    model_kind = MODEL_KIND
    _parameters = {
        "n_states_manual": integer(1, none=True), "n_states_auto": integer(1, none=True), "n_mix": integer(1),
        "delta": real(0.0, lo_open=True), "beta": real(0.0, 1.0, lo_open=True, hi_open=True),
        "rate": real(0.0, lo_open=True, none=True), "samples_per_state": real(0.0, lo_open=True),
        "max_states": integer(1), "covariance_type": options(*_COVARIANCE_TYPES), "min_covar": real(0.0, lo_open=True),
        "n_iter": integer(0), "tol": real(0.0), "random_state": integer(0, none=True),
        "subtask": integer(0, none=True), "arms": arm_list(none=True),
    }
    _fitted_arrays = {"startprob": "startprob_", "transmat": "transmat_", "means": "means_", "covars": "covars_",
                      "weights": "weights_", "obs_mean": "obs_mean_", "obs_scale": "obs_scale_"}
    _fitted_meta = {
        "n_states_manual": "n_states_manual_", "n_states_auto": "n_states_auto_", "rate": "rate_",
        "manual_duration": "manual_duration_", "auto_duration": "auto_duration_", "exit_prob": "exit_prob_",
        "exit_clamped": "exit_clamped_", "expected_manual_duration": "expected_manual_duration_",
        "constant_dims": "constant_dims_", "log_likelihood_manual": "log_likelihood_manual_",
        "log_likelihood_auto": "log_likelihood_auto_", "n_train": "n_train_", "subtask": "subtask_",
    }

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

    def fit(self, X, Y) -> "CompletionRecognizer":
        """Fit on ``X`` = manual segments and ``Y`` = the automated segments following them (sequences of
        (T_k, D) observation arrays, same D), sampled at the ``rate`` parameter."""
        self._validate_params()
        return self._fit(X, Y, self.rate, self.subtask)

    def fit_demoset(self, demoset) -> "CompletionRecognizer":
        """Fit on the (manual, automated) pairs of ``subtask`` and ``arms`` of a demonstration set."""
        self._validate_params()
        manual, automated, s = segment_pairs(demoset, self.subtask, self.arms)
        return self._fit(manual, automated, float(demoset.rate) if self.rate is None else self.rate, s)

    def _fit(self, manual, automated, rate, subtask) -> "CompletionRecognizer":
        if rate is None:
            raise LapsimError("CompletionRecognizer: rate (Hz) is needed to turn delta (s) into samples; pass rate=")
        manual = check_sequences(manual, "manual segments")
        automated = check_sequences(automated, "automated segments", manual[0].shape[1] if manual else None)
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
        self.n_features_in_ = D
        self.subtask_ = subtask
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
    def _emissions(self) -> MixtureEmissions:
        return MixtureEmissions(self.means_, self.covars_, self.weights_, self.covariance_type)

    def _check_obs(self, observations) -> np.ndarray:
        self._check_fitted()
        return check_sequences([observations], "observations", self.n_features_in_)[0]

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
    def _restore(self) -> None:
        for name in ("startprob_", "transmat_", "means_", "covars_", "weights_", "obs_mean_", "obs_scale_"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        S0, S1 = int(self.n_states_manual_), int(self.n_states_auto_)
        self.rate_ = float(self.rate_)
        S = S0 + S1
        M = int(self.n_mix)
        if self.means_.ndim != 3 or self.means_.shape[:2] != (S, M):
            raise LapsimError(f"field 'means' has shape {self.means_.shape}, expected ({S}, {M}, D)")
        D = self.means_.shape[2]
        want_cov = (S, M, D) if self.covariance_type == "diag" else (S, M, D, D)
        checks = {"startprob": (self.startprob_, (S,)), "transmat": (self.transmat_, (S, S)),
                  "weights": (self.weights_, (S, M)), "covars": (self.covars_, want_cov),
                  "obs_mean": (self.obs_mean_, (D,)), "obs_scale": (self.obs_scale_, (D,))}
        for name, (arr, shape) in checks.items():
            if arr.shape != shape:
                raise LapsimError(f"field {name!r} has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise LapsimError(f"field {name!r} contains NaN or infinite values")
        if np.any(self.transmat_ < 0) or not np.allclose(self.transmat_.sum(axis=1), 1.0, atol=1e-8):
            raise LapsimError("field 'transmat' is not a stochastic matrix")
        self.n_states_ = S
        self.n_features_in_ = D
        self.gamma_ = np.concatenate([np.zeros(S0), np.ones(S1)])
        self.n_delta_ = max(1, int(round(float(self.delta) * self.rate_)))
        self._stream = None
