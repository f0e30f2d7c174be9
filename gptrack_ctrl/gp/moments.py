r"""Exact moment matching of the GP at a Gaussian input (pure JAX).

Moment matching (Quinonero-Candela et al. 2003; Deisenroth 2010, Sec. 2.3; pilco-matlab ``gp0``/``gp1``)
--------------------------------------------------------------------------------------------------------
For :math:`x \sim \mathcal N(m, s)` and :math:`\nu_i = x_i - m`, the latent :math:`f = (f_1, \dots, f_E)`
(signal variance included, observation noise excluded) has

.. math::
    M_a &= \beta_a^\top q_a, \quad q_{ai} = \alpha_a^2 |s\Lambda_a^{-1} + I|^{-1/2}
           \exp\bigl(-\tfrac12 \nu_i^\top (s + \Lambda_a)^{-1} \nu_i\bigr),\\
    V_{:,a} &= s^{-1}\operatorname{cov}(x, f_a)
             = \textstyle\sum_i \beta_{ai} q_{ai} (s + \Lambda_a)^{-1}\nu_i,\\
    S_{ab} &= \beta_a^\top Q^{ab} \beta_b - M_a M_b
              + \delta_{ab}\bigl(\alpha_a^2 - \operatorname{tr}(iK_a Q^{aa})\bigr),\\
    Q^{ab}_{ij} &= \frac{k_a(x_i, m) k_b(x_j, m)}{\sqrt{|R|}}
                  \exp\bigl(\tfrac12 z_{ij}^\top R^{-1} s\, z_{ij}\bigr),
    \quad R = s(\Lambda_a^{-1} + \Lambda_b^{-1}) + I,
    \quad z_{ij} = \Lambda_a^{-1}\nu_i + \Lambda_b^{-1}\nu_j.

No inverse of ``s`` is formed: :math:`(s + \Lambda)^{-1} = \Lambda^{-1/2} B^{-1} \Lambda^{-1/2}` with
:math:`B = \Lambda^{-1/2} s \Lambda^{-1/2} + I \succeq I`, and :math:`R^{-1}s = P^{-1/2} R_s^{-1} P^{1/2} s`
with :math:`P = \Lambda_a^{-1} + \Lambda_b^{-1}` and :math:`R_s = P^{1/2} s P^{1/2} + I \succeq I`, so
``s`` may be singular (``s = 0`` gives back :func:`predict_latent`).

Speed
-----
The E(E+1)/2 output pairs are batched (the small D x D algebra) and looped over for the N x N work, so
each N x N block stays in cache. The log of ``Q^{ab}`` is ``[x_i, 1] G [x_j, 1]^T + r_i + c_j`` with the
data-side factor ``[X, 1]`` constant and ``r_i`` absorbed into the small factor: one N x N x (D+1) product.
The quadratic and trace terms are one reduction ``sum(W^{ab} * Q^{ab})`` with the data-only weights
``W^{ab} = beta_a beta_b^T - delta_ab iK_a`` (:func:`pair_weights`, computed once per model). That
reduction is a scalar per pair, so its forward pass also forms its small Jacobians (a second
N x N x (D+1) product, reduced to ``(D+1) x (D+1)`` for ``G`` and to ``D^2 + D + 1`` coefficients for each of
the row and column terms) and the reverse pass neither stores nor recomputes an N x N tensor, nor stores
one of size N per pair. Every quadratic form ``nu_i^T C nu_i`` of the mean, of ``V`` and of ``r``, ``c`` is
expanded around the data mean ``x_c``: ``<(x_i - x_c)(x_i - x_c)^T, C> - (x_i - x_c)^T (C + C^T) (m - x_c)
+ (m - x_c)^T C (m - x_c)``, linear in the data features ``Phi_i = [vec((x_i - x_c)(x_i - x_c)^T), x_i - x_c,
1]``, so a propagation stores no N x D x D or E x N x D tensor per step for the reverse pass. The training
set is padded to a bucket of ``N`` with zero-weight points (``beta = 0``, zero rows/columns of ``iK``), so
growing data does not recompile.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .factors import GPFactors


def _pairs(E: int) -> tuple[np.ndarray, np.ndarray]:
    """Output pairs ``(a, b)``, ``a <= b``, the E diagonal pairs first (static index arrays)."""
    a_off, b_off = np.triu_indices(E, k=1)
    ia = np.concatenate([np.arange(E), a_off])
    ib = np.concatenate([np.arange(E), b_off])
    return ia, ib


def pair_weights(factors: GPFactors) -> jax.Array:
    """Weights of the N x N contractions in :func:`moments`, one per output pair (diagonal pairs first).

    ``W^{ab} = beta_a beta_b^T - delta_ab iK_a``, so that ``beta_a^T Q^{ab} beta_b - delta_ab tr(iK_a Q^{aa})
    = sum(W^{ab} * Q^{ab})``: one N x N reduction per pair. It depends on the data only; compute it once and
    pass it to every :func:`moments` call of a propagation (it is loop-invariant).

    Returns
    -------
    [E(E+1)/2, N, N]
    """
    beta = factors.beta
    E = beta.shape[0]
    ia, ib = _pairs(E)
    W = beta[ia][:, :, None] * beta[ib][:, None, :]
    return W.at[:E].add(-factors.iK)


def _contract_pairs(L: jax.Array, cc: jax.Array, W: jax.Array, R: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per pair ``F = W * exp(L R^T + cc)`` [N, N], returned as ``F R`` [P, N, K] and ``1^T F`` [P, N].

    A loop over the pairs keeps each N x N block in cache (the batched [P, N, N] tensor does not fit).
    """
    def one(args: tuple[jax.Array, jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        l, c, w = args
        F = w * jnp.exp(l @ R.T + c[None, :])
        return F @ R, jnp.sum(F, axis=0)

    return jax.lax.map(one, (L, cc, W))


def _row_factor(G: jax.Array, rc: jax.Array, Xa: jax.Array) -> jax.Array:
    """``L_p = Xa G_p`` with ``rc_p`` added to its last column [P, N, K]."""
    return jnp.einsum("nd,pde->pne", Xa, G).at[:, :, -1].add(rc)


@jax.custom_vjp
def _q_contract(G: jax.Array, tr: jax.Array, tc: jax.Array, W: jax.Array, Xa: jax.Array,
                Phi: jax.Array) -> jax.Array:
    """``S_p = sum_{n,m} W_pnm exp(L_pn . Xa_m + cc_pm)`` [P] with ``L_p = Xa G_p + rc_p e_K^T`` and the row and
    column terms ``rc_p = Phi tr_p``, ``cc_p = Phi tc_p`` [N], linear in the data features ``Phi`` [N, F]; the
    last column of ``Xa`` [N, K] must be ones.

    The forward pass also forms the Jacobians with respect to ``G`` [P, K, K], ``tr`` and ``tc`` [P, F], so
    the reverse pass is a scaling and keeps no tensor of size N per pair. Cotangents for the data ``W``,
    ``Xa`` and ``Phi`` are exact too (recomputed; XLA removes them when, as usual, the data are not
    differentiated).
    """
    return _q_contract_fwd(G, tr, tc, W, Xa, Phi)[0]  # XLA drops the Jacobians when they are not used


def _q_contract_fwd(G: jax.Array, tr: jax.Array, tc: jax.Array, W: jax.Array, Xa: jax.Array,
                    Phi: jax.Array) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    J, cs = _contract_pairs(_row_factor(G, tr @ Phi.T, Xa), tc @ Phi.T, W, Xa)  # dS_p/dL_p, dS_p/dcc_p
    jG = jnp.einsum("nd,pne->pde", Xa, J)                                 # dS_p / dG_p = Xa^T J_p
    jr = J[:, :, -1]                                                      # dS_p / drc_p
    return jnp.sum(jr, axis=1), (jG, jr @ Phi, cs @ Phi, G, tr, tc, W, Xa, Phi)


def _q_contract_bwd(res: tuple[jax.Array, ...], g: jax.Array) -> tuple[jax.Array, ...]:
    jG, jtr, jtc, G, tr, tc, W, Xa, Phi = res
    L = _row_factor(G, tr @ Phi.T, Xa)
    dW = jax.lax.map(lambda a: a[2] * jnp.exp(a[0] @ Xa.T + a[1][None, :]), (L, tc @ Phi.T, g))  # g_p Q^p
    gF = dW * W                                                           # g_p F^p
    dXa = (jnp.einsum("pnm,pne->me", gF, L)                               # through the column factor
           + jnp.einsum("pnm,mk,pdk->nd", gF, Xa, G))                     # through L = Xa G
    dPhi = jnp.sum(gF, axis=2).T @ tr + jnp.sum(gF, axis=1).T @ tc        # through rc and cc
    return g[:, None, None] * jG, g[:, None] * jtr, g[:, None] * jtc, dW, dXa, dPhi


_q_contract.defvjp(_q_contract_fwd, _q_contract_bwd)


def moments(factors: GPFactors, m: jax.Array, s: jax.Array,
            weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Exact moments of the latent GP output at a Gaussian input ``x ~ N(m, s)``.

    Pure and jit-able; differentiable with respect to ``m`` and ``s`` (the factors are data and are
    normally not differentiated). ``s`` may be singular: it is never inverted.

    Parameters
    ----------
    factors : GPFactors
        Training inputs ``X`` [N, D], ``beta`` [E, N], ``iK`` [E, N, N] and hyperparameters.
    m : [D]
        Input mean.
    s : [D, D]
        Input covariance (symmetrised internally).
    weights : [E(E+1)/2, N, N], optional
        ``pair_weights(factors)``, precomputed once by callers that evaluate many inputs (computed here if
        omitted).

    Returns
    -------
    M : [E]
        ``E[f(x)]``.
    S : [E, E]
        ``Cov[f(x)]`` (latent: signal variance included, observation noise excluded).
    V : [D, E]
        ``inv(s) cov(x, f(x))``, so that ``cov(x, f(x)) = s @ V``.
    """
    X, beta, ell, sf2 = factors.X, factors.beta, factors.lengthscales, factors.signal_var
    W = pair_weights(factors) if weights is None else weights
    N, D = X.shape
    E = beta.shape[0]
    s = 0.5 * (s + s.T)
    eye = jnp.eye(D, dtype=s.dtype)
    il = 1.0 / ell                                                        # [E, D]
    # the data side, centred at the data mean (data only: loop-invariant in a propagation)
    xc = jnp.mean(X, axis=0)
    Xc = X - xc                                                           # [N, D]
    ones = jnp.ones((N, 1), X.dtype)
    Phi = jnp.concatenate([(Xc[:, :, None] * Xc[:, None, :]).reshape(N, D * D), Xc, ones], axis=1)
    mc = m - xc

    def quad_coef(C: jax.Array) -> jax.Array:
        """``theta_k`` [K, D*D + D + 1] with ``nu_i^T C_k nu_i = Phi_i . theta_k`` for ``nu_i = x_i - m``,
        ``C`` [K, D, D] and the data features ``Phi_i = [vec((x_i - x_c)(x_i - x_c)^T), x_i - x_c, 1]``."""
        Cm = jnp.einsum("kde,e->kd", C + jnp.swapaxes(C, 1, 2), mc)       # (C + C^T) (m - x_c)
        return jnp.concatenate([C.reshape(-1, D * D), -Cm, 0.5 * (Cm @ mc)[:, None]], axis=1)

    # ---- mean and input-output covariance: C_a = (s + Lambda_a)^-1 = iL B^-1 iL, B = iL s iL + I
    B = il[:, :, None] * s[None] * il[:, None, :] + eye                    # [E, D, D]
    LB = jnp.linalg.cholesky(B)
    Binv = jax.scipy.linalg.cho_solve((LB, True), jnp.broadcast_to(eye, B.shape))
    Ca = il[:, :, None] * Binv * il[:, None, :]                           # [E, D, D]
    lq = jnp.exp(-0.5 * quad_coef(Ca) @ Phi.T)                            # [E, N]
    c = sf2 / jnp.prod(jnp.diagonal(LB, axis1=1, axis2=2), axis=-1)       # alpha^2 |B|^-1/2
    lb = lq * beta * c[:, None]                                           # [E, N] = beta_i q_i
    M = jnp.sum(lb, axis=-1)
    # V_a = C_a sum_i beta_ai q_ai nu_i, and sum_i beta_ai q_ai nu_i = lb_a Xc - M_a (m - x_c)
    V = jnp.einsum("ade,ae->da", Ca, lb @ Xc - M[:, None] * mc[None, :])   # [D, E]

    # ---- covariance over the output pairs (a <= b)
    ia, ib = _pairs(E)
    ila, ilb = il[ia], il[ib]                                             # [P, D]
    iLa, iLb = ila**2, ilb**2                                             # Lambda^-1 diagonals
    sq = jnp.sqrt(iLa + iLb)                                              # P^1/2
    Ps = sq[:, :, None] * s[None] * sq[:, None, :]                        # P^1/2 s P^1/2
    LR = jnp.linalg.cholesky(Ps + eye)                                    # R_s = Ps + I
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(LR, axis1=1, axis2=2)), axis=-1)
    T = jax.scipy.linalg.cho_solve((LR, True), Ps) / (sq[:, :, None] * sq[:, None, :])  # R^-1 s
    T = 0.5 * (T + jnp.swapaxes(T, 1, 2))
    A = iLa[:, :, None] * T * iLb[:, None, :]                             # iLa T iLb (cross term)
    Qa = jax.vmap(jnp.diag)(iLa) - iLa[:, :, None] * T * iLa[:, None, :]  # iLa - iLa T iLa
    Qb = jax.vmap(jnp.diag)(iLb) - iLb[:, :, None] * T * iLb[:, None, :]
    const = jnp.log(sf2[ia]) + jnp.log(sf2[ib]) - half_logdet             # [P]
    t_r = (-0.5 * quad_coef(Qa)).at[:, -1].add(const)                      # row terms r_i + const = Phi_i . t_r
    t_c = -0.5 * quad_coef(Qb)                                            # column terms c_j = Phi_j . t_c
    # log Q^{ab}_ij = [x_i, 1] G [x_j, 1]^T + r_i + const + cc_j (x centred): the row terms r_i + const go
    # into the ones column of the row factor L = Xa G, against the constant data-side factor Xa = [Xc, 1]
    Am = A @ mc                                                           # [P, D]
    mAm = Am @ mc                                                         # [P]
    G = jnp.concatenate([
        jnp.concatenate([A, -Am[:, :, None]], axis=2),
        jnp.concatenate([-jnp.einsum("d,pde->pe", mc, A)[:, None, :], mAm[:, None, None]], axis=2),
    ], axis=1)                                                            # [P, D+1, D+1]
    Xa = jnp.concatenate([Xc, ones], axis=1)                              # [N, D+1]
    # beta_a^T Q^{ab} beta_b - delta_ab tr(iK_a Q^{aa}) = sum(W^{ab} * Q^{ab}): one N x N pass per pair
    Sp = _q_contract(G, t_r, t_c, W, Xa, Phi) - M[ia] * M[ib]
    Sp = Sp.at[:E].add(sf2)
    S = jnp.zeros((E, E), Sp.dtype).at[ia, ib].set(Sp).at[ib, ia].set(Sp)
    return M, S, V


_moments_jit = jax.jit(moments)
_pair_weights_jit = jax.jit(pair_weights)
