r"""The FITC sparse GP (Snelson & Ghahramani 2006; pilco-matlab ``gp2``) as factors of the exact-GP form.

With ``M`` inducing inputs ``Z`` and, per output, :math:`K_{uu} = k(Z, Z)`, :math:`K_{uf} = k(Z, X)`,
:math:`Q_{ff} = K_{fu} K_{uu}^{-1} K_{uf}` and the FITC noise
:math:`\Lambda = \operatorname{diag}(K_{ff} - Q_{ff}) + \sigma_n^2 I`,

.. math::
    \Sigma = K_{uu} + K_{uf} \Lambda^{-1} K_{fu}, \qquad
    \beta = \Sigma^{-1} K_{uf} \Lambda^{-1} y, \qquad
    iK = K_{uu}^{-1} - \Sigma^{-1}.

The predictive mean is :math:`k(x, Z) \beta` and the latent variance :math:`\alpha^2 - k(x, Z)\, iK\,
k(Z, x)`: the exact GP's formulas with ``Z`` in place of ``X``. So :class:`~gptrack_ctrl.gp.factors.GPFactors`
``(Z, beta, iK, ...)`` goes unchanged through :func:`~gptrack_ctrl.gp.moments.moments` (mean, full
covariance and input-output covariance at a Gaussian input) and :func:`~gptrack_ctrl.gp.kernel.predict_latent`,
at a cost in ``M`` instead of ``N``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .factors import GPFactors
from .kernel import se_kernel

#: relative diagonal jitter of K_uu (times the signal variance)
INDUCING_JITTER = 1e-8


def _fitc_parts(X: jax.Array, y: jax.Array, mask: jax.Array, Z: jax.Array, ell: jax.Array, sf2: jax.Array,
                sn2: jax.Array) -> tuple[jax.Array, ...]:
    """Cholesky factors of ``K_uu`` and ``Sigma``, ``Lambda`` and ``K_uf Lambda^-1 y`` of one output."""
    M = Z.shape[0]
    Kuu = se_kernel(Z, Z, ell, sf2) + INDUCING_JITTER * sf2 * jnp.eye(M, dtype=Z.dtype)
    Kuf = se_kernel(Z, X, ell, sf2) * mask[None, :]                          # padded points: no coupling
    Luu = jnp.linalg.cholesky(Kuu)
    A = jax.scipy.linalg.solve_triangular(Luu, Kuf, lower=True)               # L_uu^-1 K_uf   [M, N]
    lam = (sf2 - jnp.sum(A * A, axis=0) + sn2) * mask + (1.0 - mask)          # FITC noise (1 on padding)
    Sigma = Kuu + (Kuf / lam) @ Kuf.T
    Ls = jnp.linalg.cholesky(0.5 * (Sigma + Sigma.T))
    b = Kuf @ (y * mask / lam)                                                # K_uf Lambda^-1 y [M]
    return Luu, Ls, lam, b


def _sparse_factors_one(X: jax.Array, y: jax.Array, mask: jax.Array, Z: jax.Array, ell: jax.Array,
                        sf2: jax.Array, sn2: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``beta`` [M], ``iK`` [M, M] and whether both Cholesky factorisations succeeded, for one output."""
    eye = jnp.eye(Z.shape[0], dtype=Z.dtype)
    Luu, Ls, _, b = _fitc_parts(X, y, mask, Z, ell, sf2, sn2)
    beta = jax.scipy.linalg.cho_solve((Ls, True), b)
    iK = jax.scipy.linalg.cho_solve((Luu, True), eye) - jax.scipy.linalg.cho_solve((Ls, True), eye)
    return beta, 0.5 * (iK + iK.T), jnp.all(jnp.isfinite(Ls)) & jnp.all(jnp.isfinite(Luu))


_sparse_factors_one_jit = jax.jit(_sparse_factors_one)


def compute_sparse_factors(X: jax.Array, Y: jax.Array, mask: jax.Array, Z: jax.Array, lengthscales: jax.Array,
                           signal_var: jax.Array, noise_var: jax.Array) -> tuple[GPFactors, jax.Array]:
    """FITC factors of all outputs (padded data points masked), one compiled call per output.

    The outputs are factorised one at a time rather than as one batch: batched Cholesky factorisations and
    triangular solves of this size (``[E, M, N]``) deadlock the CPU thread pool of jaxlib 0.10 (every pool
    thread waiting inside a batched ``trsm`` for work queued behind itself).

    Parameters
    ----------
    X : [N, D]
    Y : [N, E]
    mask : [N]
        1 for real points, 0 for padding.
    Z : [M, D]
        Inducing inputs.
    lengthscales : [E, D]
    signal_var, noise_var : [E]

    Returns
    -------
    factors : GPFactors
        ``X = Z``, ``beta`` [E, M], ``iK`` [E, M, M].
    ok : [E] bool
        Whether both Cholesky factorisations of each output succeeded.
    """
    parts = [_sparse_factors_one_jit(X, Y[:, e], mask, Z, lengthscales[e], signal_var[e], noise_var[e])
             for e in range(Y.shape[1])]
    beta, iK, ok = (jnp.stack(field) for field in zip(*parts))
    return GPFactors(Z, beta, iK, lengthscales, signal_var, noise_var), ok


def fitc_neg_log_marginal_likelihood(X: jax.Array, y: jax.Array, mask: jax.Array, Z: jax.Array, ell: jax.Array,
                                     sf2: jax.Array, sn2: jax.Array) -> jax.Array:
    r"""Negative log marginal likelihood of one output under FITC, :math:`y \sim N(0, Q_{ff} + \Lambda)`.

    By the matrix inversion and determinant lemmas, with :math:`b = K_{uf}\Lambda^{-1}y`:
    :math:`y^T(Q_{ff}+\Lambda)^{-1}y = y^T\Lambda^{-1}y - b^T\Sigma^{-1}b` and
    :math:`\log|Q_{ff}+\Lambda| = \log|\Sigma| - \log|K_{uu}| + \sum\log\lambda_i`.
    """
    Luu, Ls, lam, b = _fitc_parts(X, y, mask, Z, ell, sf2, sn2)
    ym = y * mask
    c = jax.scipy.linalg.solve_triangular(Ls, b, lower=True)
    quad = jnp.sum(ym * ym / lam) - c @ c
    logdet = (2.0 * jnp.sum(jnp.log(jnp.diagonal(Ls))) - 2.0 * jnp.sum(jnp.log(jnp.diagonal(Luu)))
              + jnp.sum(jnp.log(lam) * mask))
    return 0.5 * quad + 0.5 * logdet + 0.5 * jnp.sum(mask) * math.log(2 * math.pi)


_fitc_nlml_one_jit = jax.jit(fitc_neg_log_marginal_likelihood)


def fitc_nlml_per_output(X: jax.Array, Y: jax.Array, mask: jax.Array, Z: jax.Array, lengthscales: jax.Array,
                         signal_var: jax.Array, noise_var: jax.Array) -> np.ndarray:
    """FITC negative log marginal likelihood of each output [E], one compiled call per output (see
    :func:`compute_sparse_factors`)."""
    return np.array([float(_fitc_nlml_one_jit(X, Y[:, e], mask, Z, lengthscales[e], signal_var[e], noise_var[e]))
                     for e in range(Y.shape[1])])
