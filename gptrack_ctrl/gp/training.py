r"""Hyperparameter training: the penalised negative log marginal likelihood and its L-BFGS-B minimiser.

Each output is trained on its own on a :class:`LogHyperparameters` (log length-scales, log signal std, log
noise std); the optimiser sees the flat vector ``[log ell (D), log alpha, log sn]``, split in one place
(:meth:`LogHyperparameters.from_vector`).
"""

from __future__ import annotations

import math
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from jax.flatten_util import ravel_pytree

from .._checks import as_array
from .factors import JITTERS
from .kernel import se_kernel
from .sparse import fitc_neg_log_marginal_likelihood


class GPOptimizationWarning(RuntimeWarning):
    """Hyperparameter optimisation did not converge; the best point found was kept."""


class LogHyperparameters(NamedTuple):
    """Log-hyperparameters of one output, a pytree (with a leading ``E`` axis on each field: of all outputs).

    Attributes
    ----------
    log_lengthscales : [D]
        ``log ell``.
    log_signal_std : []
        ``log alpha``.
    log_noise_std : []
        ``log sn``.
    """

    log_lengthscales: jax.Array
    log_signal_std: jax.Array
    log_noise_std: jax.Array

    @classmethod
    def from_vector(cls, theta: Any) -> LogHyperparameters:
        """Split the optimiser's flat vector ``[log ell (D), log alpha, log sn]`` [D + 2]."""
        return cls(theta[:-2], theta[-2], theta[-1])

    @classmethod
    def stack(cls, hyps: Any) -> LogHyperparameters:
        """The outputs' hyperparameters stacked along a new leading ``E`` axis (numpy leaves)."""
        return jax.tree.map(lambda *fields: np.stack(fields), *hyps)

    def output(self, e: int) -> LogHyperparameters:
        """Output ``e`` of stacked hyperparameters."""
        return jax.tree.map(lambda field: field[e], self)

    def vector(self) -> np.ndarray:
        """The flat vector ``[log ell (D), log alpha, log sn]`` of one output (the optimiser's variables)."""
        return np.concatenate([np.asarray(self.log_lengthscales, dtype=float).ravel(),
                               [float(self.log_signal_std), float(self.log_noise_std)]])


def hyper_penalty(hyp: LogHyperparameters, log_std_x: jax.Array, ls_ratio: float = 100.0, snr: float = 500.0,
                  power: int = 30) -> jax.Array:
    """pilco-style ``hypCurb`` penalty on the log-hyperparameters of one output.

    ``sum(((log ell - log std_x) / log ls_ratio)^p) + ((log alpha - log sn) / log snr)^p``: negligible
    inside ``std_x / ls_ratio < ell < std_x * ls_ratio`` and ``alpha / sn < snr``, a steep wall outside.

    Parameters
    ----------
    hyp : LogHyperparameters
        Of one output.
    log_std_x : [D]
        Log standard deviation of each input over the training data.
    ls_ratio : float
        Largest allowed ratio of a length-scale to its input's standard deviation (and of that standard
        deviation to the length-scale).
    snr : float
        Largest allowed signal-to-noise ratio ``alpha / sn``.
    power : int
        Even exponent of the wall; larger is steeper.
    """
    ls = jnp.sum(((hyp.log_lengthscales - log_std_x) / math.log(ls_ratio)) ** power)
    return ls + ((hyp.log_signal_std - hyp.log_noise_std) / math.log(snr)) ** power


def neg_log_marginal_likelihood(hyp: LogHyperparameters, X: jax.Array, y: jax.Array, mask: jax.Array,
                                jitter: jax.Array | float = 0.0) -> jax.Array:
    r"""Negative log marginal likelihood of one output (padded points masked out).

    .. math:: -\log p(y | X) = \tfrac12 y^\top (K + \sigma_n^2 I)^{-1} y
              + \tfrac12 \log|K + \sigma_n^2 I| + \tfrac{N}{2}\log 2\pi.

    Parameters
    ----------
    hyp : LogHyperparameters
        Of this output.
    X : [N, D]
    y : [N]
        Targets (padded entries ignored).
    mask : [N]
        1 for real points, 0 for padding; padded points get a unit diagonal and no coupling, which leaves
        the value and gradient unchanged.
    jitter : float
        Extra diagonal, relative to ``alpha^2``.

    Returns
    -------
    scalar (NaN when the Cholesky factorisation fails)
    """
    ell, sf2, sn2 = jnp.exp(hyp.log_lengthscales), jnp.exp(2 * hyp.log_signal_std), jnp.exp(2 * hyp.log_noise_std)
    K = se_kernel(X, X, ell, sf2) * (mask[:, None] * mask[None, :])
    K = K + jnp.diag(mask * (sn2 + jitter * sf2) + (1.0 - mask))
    L = jnp.linalg.cholesky(K)
    ym = y * mask
    alpha = jax.scipy.linalg.cho_solve((L, True), ym)
    n = jnp.sum(mask)
    return 0.5 * ym @ alpha + jnp.sum(jnp.log(jnp.diagonal(L))) + 0.5 * n * math.log(2 * math.pi)


def _objective(theta: jax.Array, X: jax.Array, y: jax.Array, mask: jax.Array, log_std_x: jax.Array,
               jitter: jax.Array) -> jax.Array:
    """The penalised NLML of one output as a function of the optimiser's flat vector."""
    hyp = LogHyperparameters.from_vector(theta)
    return neg_log_marginal_likelihood(hyp, X, y, mask, jitter) + hyper_penalty(hyp, log_std_x)


_objective_vg = jax.jit(jax.value_and_grad(_objective))
_nlml_jit = jax.jit(jax.vmap(neg_log_marginal_likelihood, in_axes=(0, None, 1, None, 0)))


def _check_data(X: object, Y: object) -> tuple[np.ndarray, np.ndarray]:
    X = as_array("X", X, (None, None))
    Y = np.asarray(Y, dtype=float) if not isinstance(Y, np.ndarray) else Y
    if np.ndim(Y) == 1:
        Y = np.reshape(Y, (-1, 1))
    Y = as_array("Y", Y, (X.shape[0], None))
    N, D = X.shape
    if D < 1 or Y.shape[1] < 1:
        raise ValueError(f"X and Y need at least one column, got X {list(X.shape)}, Y {list(Y.shape)}")
    if N < D:
        raise ValueError(f"X has N={N} points but D={D} inputs; the GP needs at least as many points as "
                         f"inputs (N >= D)")
    return X, Y


def _target_scale(Y: np.ndarray) -> np.ndarray:
    """Per-output target scale: the std, or for (nearly) constant targets their RMS (floored at 1e-6)."""
    std = Y.std(axis=0)
    rms = np.sqrt(np.mean(Y**2, axis=0))
    floor = 1e-6 * np.maximum(1.0, np.abs(Y).max(axis=0))
    const = std < floor
    if np.any(const):
        warnings.warn(f"targets of output(s) {np.flatnonzero(const).tolist()} are (nearly) constant; "
                      f"using their RMS (at least {floor[const].tolist()}) as their scale",
                      GPOptimizationWarning, stacklevel=3)
    return np.where(const, np.maximum(rms, floor), std)


def _input_scale(X: np.ndarray) -> np.ndarray:
    """Per-input std over the data (1 for constant inputs, whose length-scale is then irrelevant)."""
    std = X.std(axis=0)
    return np.where(std > 1e-12 * np.maximum(1.0, np.abs(X).max(axis=0)), std, 1.0)


def _pad_data(X: np.ndarray, Y: np.ndarray, n_pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    N = X.shape[0]
    extra = n_pad - N
    Xp = np.concatenate([X, np.repeat(X[-1:], extra, axis=0)], axis=0)
    Yp = np.concatenate([Y, np.zeros((extra, Y.shape[1]))], axis=0)
    mask = np.concatenate([np.ones(N), np.zeros(extra)])
    return Xp, Yp, mask


def _fitc_output_objective(Z: jax.Array, hyp: LogHyperparameters, X: jax.Array, y: jax.Array, mask: jax.Array,
                           log_std_x: jax.Array) -> jax.Array:
    """The penalised FITC NLML of one output as a function of the inducing inputs ``Z`` and its hyperparameters."""
    ell, sf2, sn2 = jnp.exp(hyp.log_lengthscales), jnp.exp(2 * hyp.log_signal_std), jnp.exp(2 * hyp.log_noise_std)
    return fitc_neg_log_marginal_likelihood(X, y, mask, Z, ell, sf2, sn2) + hyper_penalty(hyp, log_std_x)


def _fitc_objective(theta: jax.Array, X: jax.Array, y: jax.Array, mask: jax.Array, log_std_x: jax.Array,
                    Z: jax.Array) -> jax.Array:
    """The penalised FITC NLML of one output, inducing inputs ``Z`` fixed, of the optimiser's flat vector."""
    return _fitc_output_objective(Z, LogHyperparameters.from_vector(theta), X, y, mask, log_std_x)


_fitc_objective_vg = jax.jit(jax.value_and_grad(_fitc_objective))


_fitc_output_vg = jax.jit(jax.value_and_grad(_fitc_output_objective, argnums=(0, 1)))


def optimize_inducing(Z: np.ndarray, hyps: LogHyperparameters, X: jax.Array, Y: jax.Array, mask: jax.Array,
                      log_std_x: jax.Array, lo: LogHyperparameters, hi: LogHyperparameters,
                      maxiter: int) -> tuple[np.ndarray, LogHyperparameters, bool]:
    """Optimise the shared inducing inputs jointly with every output's hyperparameters (FITC marginal likelihood).

    L-BFGS-B on ``[vec Z, hyperparameters]`` (flattened with :func:`jax.flatten_util.ravel_pytree`), the
    inducing inputs unbounded and the hyperparameters within ``lo``/``hi`` (fields with a leading ``E`` axis).
    The objective is the sum over outputs of the penalised FITC NLML, each output one compiled call (batched
    factorisations of this size deadlock jaxlib 0.10's CPU thread pool).

    Returns
    -------
    Z : ndarray [M, D]
    hyps : LogHyperparameters
    converged : bool
        False also when no better finite point than the start was found (the start is then returned).
    """
    flat0, unravel = ravel_pytree((jnp.asarray(Z), LogHyperparameters(*map(jnp.asarray, hyps))))
    lo_flat = ravel_pytree((jnp.full(Z.shape, -jnp.inf), LogHyperparameters(*map(jnp.asarray, lo))))[0]
    hi_flat = ravel_pytree((jnp.full(Z.shape, jnp.inf), LogHyperparameters(*map(jnp.asarray, hi))))[0]

    def fun(theta: np.ndarray) -> tuple[float, np.ndarray]:
        Zt, ht = unravel(jnp.asarray(theta))
        val, gZ, gh = 0.0, jnp.zeros_like(Zt), []
        for e in range(Y.shape[1]):
            v, (gz, g) = _fitc_output_vg(Zt, ht.output(e), X, Y[:, e], mask, log_std_x)
            val, gZ = val + v, gZ + gz
            gh.append(g)
        grads = (gZ, LogHyperparameters.stack(gh))
        grad = np.asarray(ravel_pytree(grads)[0])
        if not (np.isfinite(float(val)) and np.all(np.isfinite(grad))):
            return 1e300, np.zeros_like(theta)
        return float(val), grad

    x0 = np.asarray(flat0)
    f0, _ = fun(x0)
    bounds = [(None if not np.isfinite(a) else a, None if not np.isfinite(b) else b)
              for a, b in zip(np.asarray(lo_flat), np.asarray(hi_flat))]
    res = scipy.optimize.minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": maxiter})
    if not (np.isfinite(res.fun) and res.fun < f0):
        return np.asarray(Z), hyps, bool(res.success) and f0 < 1e300
    Zt, ht = unravel(jnp.asarray(res.x))
    ok = bool(res.success) or "ABNORMAL" in str(res.message).upper()
    return np.asarray(Zt), LogHyperparameters(*(np.asarray(f) for f in ht)), ok


def _minimize(X: jax.Array, y: jax.Array, mask: jax.Array, log_std_x: jax.Array, x0: np.ndarray,
              lo: np.ndarray, hi: np.ndarray, maxiter: int,
              inducing: jax.Array | None = None) -> tuple[float, np.ndarray, bool] | None:
    """One L-BFGS-B run; a failed Cholesky is retried with growing jitter. ``None`` if never finite.

    With ``inducing`` inputs ``Z`` the objective is the penalised FITC marginal likelihood (its ``K_uu``
    carries a fixed jitter, so there is nothing to retry).
    """
    state = {"jitter": 0.0}
    jitters = JITTERS if inducing is None else (0.0,)   # FITC's objective does not depend on the level

    def fun(theta: np.ndarray) -> tuple[float, np.ndarray]:
        th = jnp.asarray(theta)
        for level in [j for j in jitters if j >= state["jitter"]]:
            if inducing is None:
                val, grad = _objective_vg(th, X, y, mask, log_std_x, jnp.asarray(level))
            else:
                val, grad = _fitc_objective_vg(th, X, y, mask, log_std_x, inducing)
            val, grad = float(val), np.asarray(grad)
            if np.isfinite(val) and np.all(np.isfinite(grad)):
                state["jitter"] = level
                return val, grad
        return 1e300, np.zeros_like(theta)

    f0, _ = fun(x0)
    if f0 >= 1e300:
        return None
    res = scipy.optimize.minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                                  options={"maxiter": maxiter})
    x, f = np.asarray(res.x), float(res.fun)
    if not np.isfinite(f) or f >= 1e300:
        return f0, x0, False
    ok = bool(res.success) or ("ABNORMAL" in str(res.message).upper() and f < f0)
    return f, x, ok
