r"""Gaussian beliefs: linear (Kalman) propagation and conditional-independence cross-covariances.

Every function here is plain array code: it runs on numpy arrays and, unchanged, on JAX arrays inside a
``jax.jit``/``jax.lax.scan`` trace (the namespace is taken from the arguments). The LQ design and the learned
belief propagation both use it.

Conditional independence (Hall et al. 2011, Sec. II-B): if :math:`a \perp c \mid b` and all are jointly
Gaussian, then

.. math:: \operatorname{cov}(a, c) = \operatorname{cov}(a, b)\,\operatorname{cov}(b)^{-1}\operatorname{cov}(b, c).

The term :math:`\operatorname{cov}(b)^{-1}\operatorname{cov}(b, a)` is often available in closed form (the GP
moment-matching routine returns it directly), so the possibly singular :math:`\operatorname{cov}(b)` never
has to be inverted.
"""

from __future__ import annotations

from typing import Any

from ._xp import namespace

Array = Any


def linear_predict(mean: Array, cov: Array, A: Array, B: Array | None = None,
                   noise_cov: Array | None = None) -> tuple[Array, Array, Array]:
    r"""Push :math:`x \sim N(\text{mean}, \text{cov})` through :math:`x' = A x + B n`, :math:`n \sim N(0, \Sigma_n)`.

    This is the Kalman predict step.

    Parameters
    ----------
    mean : array [d]
    cov : array [d, d]
    A : array [d', d]
    B : array [d', w], optional
        Noise input matrix; no process noise when omitted.
    noise_cov : array [w, w], optional
        Covariance of ``n``; identity when omitted (and ``B`` given).

    Returns
    -------
    mean_next : array [d']
        :math:`A\,\text{mean}`.
    cov_next : array [d', d']
        :math:`A\,\text{cov}\,A^T + B \Sigma_n B^T`.
    cross : array [d, d']
        :math:`\operatorname{cov}(x, x') = \text{cov}\,A^T`.
    """
    cross = cov @ A.T
    cov_next = A @ cross
    if B is not None:
        cov_next = cov_next + (B @ B.T if noise_cov is None else B @ noise_cov @ B.T)
    return A @ mean, symmetrize(cov_next), cross


def conditional_cross_cov(gain_ba: Array, cov_bc: Array) -> Array:
    r"""Cross-covariance of two variables that are independent given a third.

    Parameters
    ----------
    gain_ba : array [db, da]
        :math:`\operatorname{cov}(b)^{-1}\operatorname{cov}(b, a)` (for a GP output ``a`` at input ``b``
        this is the ``inv(s) C`` term of moment matching).
    cov_bc : array [db, dc]
        :math:`\operatorname{cov}(b, c)`.

    Returns
    -------
    array [da, dc]
        :math:`\operatorname{cov}(a, c) = \operatorname{cov}(a, b)\operatorname{cov}(b)^{-1}\operatorname{cov}(b, c)`.
    """
    return gain_ba.T @ cov_bc


def joint(mean_a: Array, cov_a: Array, mean_b: Array, cov_b: Array, cov_ab: Array) -> tuple[Array, Array]:
    """Stack two jointly Gaussian blocks into one belief.

    Parameters
    ----------
    mean_a : array [da]
    cov_a : array [da, da]
    mean_b : array [db]
    cov_b : array [db, db]
    cov_ab : array [da, db]
        :math:`\\operatorname{cov}(a, b)`.

    Returns
    -------
    mean : array [da + db]
    cov : array [da + db, da + db]
    """
    xp = namespace(mean_a, cov_a, mean_b, cov_b, cov_ab)
    mean = xp.concatenate([mean_a, mean_b])
    cov = xp.concatenate([xp.concatenate([cov_a, cov_ab], axis=1),
                          xp.concatenate([cov_ab.T, cov_b], axis=1)], axis=0)
    return mean, cov


def symmetrize(cov: Array) -> Array:
    """Return ``(cov + cov.T) / 2`` (removes round-off asymmetry)."""
    return 0.5 * (cov + cov.T)
