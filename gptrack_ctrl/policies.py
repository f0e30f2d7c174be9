"""Learned policies on the augmented state and their Gaussian moments.

Two sine-squashed policies ``u = u_max * sin(v)`` (pilco-matlab's ``conlin``/``conQuad`` followed by ``gSin``):

- :class:`LinearPolicy`: ``v = K x_tr + b``;
- :class:`QuadraticPolicy`: ``v = K x_tr + L z_tr + b`` with ``z_tr`` the pairwise products
  ``x_i x_j`` (``i <= j``) in row-major upper-triangle order, i.e. the order of ``numpy.triu_indices(q)``:
  ``(0,0), (0,1), ..., (0,q-1), (1,1), (1,2), ..., (q-1,q-1)``.

and four clipped ones, the form of an LQ tracker with an input bound (one input):

- :class:`SaturatedLinearPolicy`: ``u = clip(K x_tr + b, -u_max, u_max)``;
- :class:`SaturatedQuadraticPolicy`: ``u = clip(K x_tr + L z_tr + b, -u_max, u_max)``;
- :class:`NestedSaturatedPolicy`: ``u = clip(K x_tr + clip(G x_tr[inner], -c, c) + b, -u_max, u_max)``, a
  nested saturation that bounds what one part of the law (a cart's tracking) takes from the input;
- :class:`NestedQuadraticPolicy`: the same with ``L z_tr`` added outside the inner clip.

The sine squashes every input below the linear law's (``|sin v| < |v|``), so the sine image of an LQ gain drops
the pole where the clipped LQ law does not; the clipped classes hold the LQ law itself.

For a Gaussian input ``x_tr ~ N(mean, cov)`` each policy returns ``(M, S, C)``: the mean ``E[u]`` [m], the
covariance ``cov(u)`` [m, m] and the input-output covariance ``C = cov(x_tr, u)`` [q, m] (not premultiplied by
``inv(cov)``, so singular input covariances are fine).

- Linear: ``v`` is exactly Gaussian, so the moments are exact.
- Quadratic: the mean and covariance of ``v`` and ``cov(x_tr, v)`` are exact (Gaussian fourth moments,
  Isserlis); ``v`` is then moment-matched by a Gaussian jointly Gaussian with ``x_tr`` (as in PILCO) and the
  sine moments are taken under that Gaussian.
- Saturated linear: ``v`` is exactly Gaussian and the clipped moments are the truncated-normal ones, so the
  moments are exact (:func:`clip_moments`). Saturated quadratic and the nested ones: the clip of the
  moment-matched ``v``, whose own moments are exact (:func:`quadratic_v_moments`; for the nested quadratic
  policy :func:`nested_quadratic_v_moments`), as for the sine.

The maths is written once as pure JAX functions (:func:`sin_moments`, :func:`linear_moments`, :func:`clip_moments`,
:func:`quadratic_v_moments`, :func:`quadratic_moments`, :func:`pairwise_product_moments`,
:func:`nested_quadratic_v_moments`), usable under
``jax.jit``/``jax.grad``/``jax.lax.scan`` with float64 inputs. The policy classes are JAX pytrees (the
parameter arrays are the leaves, ``u_max`` is static), so a policy goes into a jitted function as it is::

    loss = lambda policy: jnp.sum(policy.jax_moments(mean, cov)[0])   # pure in the policy's leaves
    grad = jax.grad(loss)(policy)                                     # a policy of the same structure
    flat, unravel = jax.flatten_util.ravel_pytree(policy)             # flat = policy.params

and their numpy methods (``policy(x_tr)``, ``policy.moments(mean, cov)``) check the arguments, scope
float64 and return numpy arrays.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jax.scipy.stats import norm

from . import _io
from ._checks import as_array, as_psd, as_vector, check_rng, positive_int, read_only_copy
from ._numpy_api import float64, numpy_api

__all__ = [
    "LinearPolicy",
    "NestedQuadraticPolicy",
    "NestedSaturatedPolicy",
    "POLICY_TYPES",
    "Policy",
    "QuadraticPolicy",
    "SaturatedLinearPolicy",
    "SaturatedQuadraticPolicy",
    "clip_moments",
    "linear_moments",
    "load_policy",
    "n_pairs",
    "nested_quadratic_v_moments",
    "pairwise_indices",
    "pairwise_product_moments",
    "pairwise_products",
    "policy_from_dict",
    "quadratic_moments",
    "quadratic_v_moments",
    "sin_moments",
]

Array = jax.Array


# ---------------------------------------------------------------------------------------------------------
# Pure JAX maths
# ---------------------------------------------------------------------------------------------------------


def n_pairs(q: int) -> int:
    """Number of pairwise products ``x_i x_j`` (``i <= j``) of a ``q``-vector: ``q (q + 1) / 2``."""
    return q * (q + 1) // 2


@lru_cache(maxsize=64)
def pairwise_indices(q: int) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays ``(I, J)`` of the pairs ``i <= j`` in row-major upper-triangle order (``triu_indices``).

    The arrays are read-only numpy int arrays, built once per ``q``.
    """
    rows, cols = np.triu_indices(q)
    rows.setflags(write=False)
    cols.setflags(write=False)
    return rows, cols


def pairwise_products(x: Array) -> Array:
    """Pairwise products ``z = [x_i x_j]_{i <= j}`` of ``x`` [..., q] -> [..., q(q+1)/2]."""
    rows, cols = pairwise_indices(x.shape[-1])
    return x[..., rows] * x[..., cols]


def _symmetric_from_pairs(L: Array, q: int) -> Array:
    """Symmetric ``A`` [m, q, q], ``x^T A_k x = L_k z(x)``: ``A_ii = L_ii``, ``A_ij = A_ji = L_ij / 2``."""
    rows, cols = pairwise_indices(q)
    half = 0.5 * L
    A = jnp.zeros((L.shape[0], q, q), dtype=L.dtype)
    return A.at[:, rows, cols].add(half).at[:, cols, rows].add(half)


def _exp_diff(a: Array, s: Array) -> Array:
    """``exp(a + s) - exp(a)`` for ``a + s <= 0``: ``exp(a) expm1(s)`` when ``|s| < 1`` (no cancellation),
    the plain difference otherwise (no ``0 * inf`` when ``exp(a)`` underflows and ``expm1(s)`` overflows).
    The unused branch is fed a safe value so that gradients stay finite."""
    small = jnp.abs(s) < 1.0
    s_small = jnp.where(small, s, 0.0)
    return jnp.where(small, jnp.exp(a) * jnp.expm1(s_small), jnp.exp(a + s) - jnp.exp(a))


def _sin_core(mean_v: Array, cov_v: Array, u_max: Array) -> tuple[Array, Array, Array]:
    """Sine moments and the gain ``g``: ``cov(w, u) = cov(w, v) diag(g)`` for ``(w, v)`` jointly Gaussian."""
    s = jnp.diagonal(cov_v)
    damp = jnp.exp(-0.5 * s)
    M = u_max * damp * jnp.sin(mean_v)
    log_pair = -0.5 * (s[:, None] + s[None, :])
    cos_diff = jnp.cos(mean_v[:, None] - mean_v[None, :])
    cos_sum = jnp.cos(mean_v[:, None] + mean_v[None, :])
    S = 0.5 * (_exp_diff(log_pair, cov_v) * cos_diff - _exp_diff(log_pair, -cov_v) * cos_sum)
    S = S * (u_max[:, None] * u_max[None, :])
    S = 0.5 * (S + S.T)
    gain = u_max * damp * jnp.cos(mean_v)
    return M, S, gain


def sin_moments(mean_v: Array, cov_v: Array, u_max: Array) -> tuple[Array, Array, Array]:
    """Exact moments of ``u = u_max * sin(v)`` for ``v ~ N(mean_v, cov_v)`` (pilco-matlab ``gSin``).

    Parameters
    ----------
    mean_v : Array [m]
    cov_v : Array [m, m]
    u_max : Array [m]
        Positive amplitudes.

    Returns
    -------
    M : Array [m]
        ``M_i = u_max_i exp(-s_ii / 2) sin(mu_i)``.
    S : Array [m, m]
        ``S_ij = u_i u_j / 2 exp(-(s_ii + s_jj) / 2) [(e^{s_ij} - 1) cos(mu_i - mu_j)
        - (e^{-s_ij} - 1) cos(mu_i + mu_j)]`` (written with ``expm1``, no cancellation).
    C : Array [m, m]
        ``cov(v, u) = cov_v diag(u_max cos(mu) exp(-s_ii / 2))`` (Stein's lemma, no ``inv(cov_v)``).
    """
    M, S, gain = _sin_core(mean_v, cov_v, u_max)
    return M, S, cov_v * gain[None, :]


def linear_moments(K: Array, b: Array, u_max: Array, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
    """Exact moments of ``u = u_max sin(K x + b)`` for ``x ~ N(mean, cov)``.

    Parameters
    ----------
    K : Array [m, q]
    b : Array [m]
    u_max : Array [m]
    mean : Array [q]
    cov : Array [q, q]

    Returns
    -------
    M : Array [m]
        ``E[u]``.
    S : Array [m, m]
        ``cov(u)``.
    C : Array [q, m]
        ``cov(x, u) = cov K^T diag(g)`` with ``g = u_max cos(K mean + b) exp(-diag(K cov K^T) / 2)``.
    """
    mean_v = K @ mean + b
    cov_xv = cov @ K.T
    cov_v = K @ cov_xv
    cov_v = 0.5 * (cov_v + cov_v.T)
    M, S, gain = _sin_core(mean_v, cov_v, u_max)
    return M, S, cov_xv * gain[None, :]


def _floored_std(var: Array) -> Array:
    """``sqrt(max(var, 0) + 1e-300)``: a standard deviation that stays positive, with finite gradients, at 0."""
    # where (not maximum) so that the gradient at var = 0 is the branch's own, not half of it
    return jnp.sqrt(jnp.where(var >= 0.0, var, 0.0) + 1e-300)


def clip_moments(mean_v: Array, var_v: Array, u_max: Array) -> tuple[Array, Array, Array]:
    r"""Exact moments of ``u = clip(v, -u_max, u_max)`` for one Gaussian ``v ~ N(mean_v, var_v)``.

    With :math:`s = \sqrt{var_v}`, :math:`\alpha = (-u_{max} - \mu) / s`, :math:`\beta = (u_{max} - \mu) / s`
    and :math:`Z = \Phi(\beta) - \Phi(\alpha)`, the probability that the bound is inactive:

    - :math:`E[u] = u_{max} (\Phi(-\beta) - \Phi(\alpha)) + \mu Z + s (\phi(\alpha) - \phi(\beta))`;
    - :math:`E[u^2] = u_{max}^2 (\Phi(\alpha) + \Phi(-\beta)) + (\mu^2 + s^2) Z
      + s ((\mu - u_{max}) \phi(\alpha) - (\mu + u_{max}) \phi(\beta))`;
    - :math:`cov(w, u) = cov(w, v) Z` for any ``w`` jointly Gaussian with ``v`` (Stein's lemma: the clip's
      derivative is the indicator of the inactive bound).

    Parameters
    ----------
    mean_v : Array []
    var_v : Array []
        Non-negative; a variance of 0 gives the deterministic clip and its derivatives (a 1e-300 floor under the
        square root), except at ``mean_v = ±u_max`` exactly, where the clip has a kink.
    u_max : Array []

    Returns
    -------
    M : Array []
        ``E[u]``.
    S : Array []
        ``var(u)``.
    Z : Array []
        ``P(|v| < u_max)``, the gain of the input-output covariance.
    """
    s = _floored_std(var_v)
    alpha, beta = (-u_max - mean_v) / s, (u_max - mean_v) / s
    pdf_a, pdf_b = norm.pdf(alpha), norm.pdf(beta)
    low, high = norm.cdf(alpha), norm.cdf(-beta)  # P(v < -u_max), P(v > u_max)
    # P(|v| < u_max) as a difference of two small tails when the mean is beyond a bound (no cancellation)
    Z = jnp.where(mean_v >= 0.0, norm.cdf(beta) - norm.cdf(alpha), norm.cdf(-alpha) - norm.cdf(-beta))
    M = u_max * (high - low) + mean_v * Z + s * (pdf_a - pdf_b)
    M2 = u_max**2 * (low + high) + (mean_v**2 + s**2) * Z + s * ((mean_v - u_max) * pdf_a - (mean_v + u_max) * pdf_b)
    S = M2 - M**2
    return M, jnp.where(S >= 0.0, S, 0.0), Z


def pairwise_product_moments(mean: Array, cov: Array) -> tuple[Array, Array, Array]:
    """Exact moments of the products ``z = [x_i x_j]_{i <= j}`` for ``x ~ N(mean, cov)`` (Isserlis).

    With ``mu = mean``, ``s = cov``:

    - ``E[x_i x_j] = s_ij + mu_i mu_j``;
    - ``cov(x_a, x_i x_j) = mu_i s_aj + mu_j s_ai``;
    - ``cov(x_i x_j, x_k x_l) = s_ik s_jl + s_il s_jk + mu_i mu_k s_jl + mu_i mu_l s_jk + mu_j mu_k s_il
      + mu_j mu_l s_ik``.

    Returns
    -------
    Ez : Array [P]
    Szz : Array [P, P]
    Cxz : Array [q, P]
        ``cov(x, z)``; ``P = q (q + 1) / 2``, pairs in :func:`pairwise_indices` order.
    """
    rows, cols = pairwise_indices(mean.shape[0])
    mi, mj = mean[rows], mean[cols]
    Ez = cov[rows, cols] + mi * mj
    Cxz = cov[:, cols] * mi[None, :] + cov[:, rows] * mj[None, :]
    s_ii = cov[rows][:, rows]  # s_{i k}
    s_jj = cov[cols][:, cols]  # s_{j l}
    s_ij = cov[rows][:, cols]  # s_{i l}
    s_ji = cov[cols][:, rows]  # s_{j k}
    Szz = (
        s_ii * s_jj
        + s_ij * s_ji
        + jnp.outer(mi, mi) * s_jj
        + jnp.outer(mi, mj) * s_ji
        + jnp.outer(mj, mi) * s_ij
        + jnp.outer(mj, mj) * s_ii
    )
    return Ez, 0.5 * (Szz + Szz.T), Cxz


def quadratic_v_moments(K: Array, L: Array, b: Array, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
    """Exact mean, covariance of ``v = K x + L z(x) + b`` and ``cov(x, v)`` for ``x ~ N(mean, cov)``.

    The quadratic part is written as ``x^T A_k x`` with symmetric ``A_k`` (``A_ii = L_ii``,
    ``A_ij = A_ji = L_ij / 2``), and Gaussian fourth moments give

    - ``E[v_k] = K_k mu + b_k + tr(A_k s) + mu^T A_k mu``;
    - ``cov(x, v) = s K^T + D``, ``D[:, k] = 2 s A_k mu`` (``= cov(x, z) L^T``);
    - ``cov(v) = K s K^T + K D + D^T K^T + Q2``, ``Q2_kl = 2 tr(A_k s A_l s) + 4 mu^T A_k s A_l mu``
      (``= L cov(z) L^T``).

    This is algebraically identical to the feature route of :func:`pairwise_product_moments` but costs
    ``O(m^2 q^3)`` instead of ``O(q^4)`` memory.

    Returns
    -------
    mean_v : Array [m]
    cov_v : Array [m, m]
    cov_xv : Array [q, m]
    """
    q = mean.shape[0]
    A = _symmetric_from_pairs(L, q)
    A_mu = jnp.einsum("kij,j->ki", A, mean)  # [m, q]
    A_s = jnp.einsum("kij,jl->kil", A, cov)  # [m, q, q]
    mean_v = K @ mean + b + jnp.einsum("kii->k", A_s) + A_mu @ mean
    D = 2.0 * cov @ A_mu.T  # [q, m]
    cov_xv = cov @ K.T + D
    Q2 = 2.0 * jnp.einsum("kij,lji->kl", A_s, A_s) + 4.0 * A_mu @ cov @ A_mu.T
    KD = K @ D
    cov_v = K @ cov @ K.T + KD + KD.T + Q2
    return mean_v, 0.5 * (cov_v + cov_v.T), cov_xv


def quadratic_moments(
    K: Array, L: Array, b: Array, u_max: Array, mean: Array, cov: Array
) -> tuple[Array, Array, Array]:
    """Moments of ``u = u_max sin(K x + L z(x) + b)`` for ``x ~ N(mean, cov)``.

    ``v`` moments are exact (:func:`quadratic_v_moments`); ``(x, v)`` is then treated as jointly Gaussian
    with those moments (PILCO's moment matching), so ``M``, ``S`` follow :func:`sin_moments` and
    ``C = cov(x, u) = cov(x, v) diag(u_max cos(E v) exp(-var(v) / 2))``.

    Returns
    -------
    M : Array [m]
    S : Array [m, m]
    C : Array [q, m]
    """
    mean_v, cov_v, cov_xv = quadratic_v_moments(K, L, b, mean, cov)
    M, S, gain = _sin_core(mean_v, cov_v, u_max)
    return M, S, cov_xv * gain[None, :]


# ---------------------------------------------------------------------------------------------------------
# Policy classes: pytrees (the parameter arrays are the leaves, ``u_max`` is static structure)
# ---------------------------------------------------------------------------------------------------------


def _check_u_max(u_max: object, m: int) -> np.ndarray:
    if u_max is None:
        raise ValueError("u_max must be given (positive scalar or array of shape [m]); the policies "
                         "saturate at +-u_max")
    arr = np.asarray(u_max, dtype=float)
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    arr = as_vector("u_max", arr, m)
    if np.any(arr <= 0):
        raise ValueError(f"u_max must be positive, got {arr.tolist()}")
    return arr


def _lq_law(tracker: Any, target: str) -> tuple[np.ndarray, np.ndarray]:
    """``(K [m, q], u_max [m])`` of an LQ tracker ``u = clip(-K x_tr, -u_max, u_max)``, mapped to ``target``."""
    K = as_array("tracker.K", getattr(tracker, "K", None), (None, None))
    if getattr(tracker, "u_max", None) is None:
        raise ValueError(f"tracker.u_max is None: design the LQ tracker with u_max (e.g. plant.u_max) "
                         f"to map it to {target}")
    return K, _check_u_max(tracker.u_max, K.shape[0])


class _Policy:
    """Shared machinery of the policies: a JAX pytree whose leaves are the parameter arrays.

    The pure methods (:meth:`jax_apply`, :meth:`jax_moments`) work on any leaves, concrete or traced, so a
    policy is passed to ``jax.jit``/``jax.grad`` as it is and the gradient is a policy of the same structure.
    The numpy methods check their arguments and return numpy arrays.
    """

    kind: ClassVar[str] = ""
    _fields: ClassVar[tuple[str, ...]] = ()
    #: structure beside ``u_max`` that is static in the pytree (tuples of ints), passed to the constructor by name
    _static: ClassVar[tuple[str, ...]] = ()

    def __init__(self, K: object, b: object, u_max: object) -> None:
        K_arr = as_array("K", K, (None, None))
        m, q = K_arr.shape
        if m < 1 or q < 1:
            raise ValueError(f"K must have shape [m, q] with m, q >= 1, got {list(K_arr.shape)}")
        self.K = read_only_copy(K_arr)
        self.b = read_only_copy(as_vector("b", b, m))
        self.u_max = read_only_copy(_check_u_max(u_max, m))

    # --- pytree -------------------------------------------------------------------------------------
    def tree_flatten(self) -> tuple[tuple[Array, ...], tuple[Any, ...]]:
        static = tuple(getattr(self, name) for name in self._static)
        return tuple(getattr(self, name) for name in self._fields), (tuple(np.asarray(self.u_max).tolist()), static)

    @classmethod
    def tree_unflatten(cls, aux: tuple[Any, ...], leaves: tuple[Any, ...]) -> _Policy:
        u_max, static = aux
        obj = object.__new__(cls)
        for name, leaf in zip(cls._fields, leaves):
            setattr(obj, name, leaf)
        for name, value in zip(cls._static, static):
            setattr(obj, name, value)
        obj.u_max = np.asarray(u_max)
        return obj

    def _static_kwargs(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self._static}

    # --- shape and parameters -----------------------------------------------------------------------
    @property
    def q(self) -> int:
        """Input dimension (augmented state ``x_tr``)."""
        return int(self.K.shape[1])

    @property
    def m(self) -> int:
        """Number of inputs."""
        return int(self.K.shape[0])

    @property
    def n_params(self) -> int:
        """Length of the flat parameter vector."""
        return sum(int(np.prod(np.shape(getattr(self, name)))) for name in self._fields)

    @property
    def params(self) -> np.ndarray:
        """Flat parameter vector (float64 copy): the leaves raveled in order (see the class docstring)."""
        with float64():
            flat, _ = ravel_pytree(self)
            return np.asarray(flat, dtype=np.float64)

    def with_params(self, theta: object) -> _Policy:
        """Return a new policy of the same structure and ``u_max`` with parameters ``theta`` [n_params]."""
        theta = as_vector("theta", theta, self.n_params)
        with float64():
            _, unravel = ravel_pytree(self)
            parts = unravel(jnp.asarray(theta))
        return type(self)(**{name: np.asarray(getattr(parts, name)) for name in self._fields}, u_max=self.u_max,
                          **self._static_kwargs())

    # --- pure JAX -----------------------------------------------------------------------------------
    def jax_v(self, x: Array) -> Array:
        """Pure pre-squash signal ``v(x)`` for ``x`` [..., q] -> [..., m] (before the sine or the clip)."""
        raise NotImplementedError

    def jax_apply(self, x: Array) -> Array:
        """Pure ``u = u_max sin(v(x))`` for ``x`` [..., q] -> [..., m] (the sine policies)."""
        return jnp.asarray(self.u_max) * jnp.sin(self.jax_v(x))

    def jax_moments(self, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        """Pure ``(M [m], S [m, m], C [q, m])`` of ``u`` for ``x_tr ~ N(mean, cov)``.

        Differentiable in the policy's leaves and in both arguments, safe inside ``jax.lax.scan``.
        """
        raise NotImplementedError

    # --- numpy-facing methods ------------------------------------------------------------------------
    def _check_x(self, x_tr: object) -> np.ndarray:
        if np.ndim(x_tr) == 2:
            return as_array("x_tr", x_tr, (None, self.q))
        return as_array("x_tr", x_tr, (self.q,))

    def _check_gaussian(self, mean: object, cov: object) -> tuple[np.ndarray, np.ndarray]:
        return as_vector("mean", mean, self.q), as_psd("cov", cov, self.q)

    @numpy_api
    def __call__(self, x_tr: object) -> np.ndarray:
        """Policy output ``u`` [m] for ``x_tr`` [q], or [N, m] for a batch [N, q]."""
        return _apply(self, self._check_x(x_tr))

    @numpy_api
    def moments(self, mean: object, cov: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Moments ``(M [m], S [m, m], C [q, m])`` of ``u`` for ``x_tr ~ N(mean [q], cov [q, q])``.

        ``C = cov(x_tr, u)`` (not premultiplied by ``inv(cov)``).
        """
        return _moments(self, *self._check_gaussian(mean, cov))

    @numpy_api
    def small_signal_gain(self) -> np.ndarray:
        """``du/dx_tr`` at ``x_tr = 0`` [m, q]: the linear law the policy applies near the origin (for a clipped
        policy ``K`` itself, for a sine one ``u_max K``)."""
        return jax.jacfwd(self.jax_apply)(jnp.zeros(self.q))

    # --- persistence --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain description: ``{"kind": str, "u_max": array, <parameter arrays>, <static structure>}`` (copies)."""
        out: dict[str, Any] = {"kind": self.kind}
        out.update({name: np.array(getattr(self, name)) for name in self._fields})
        out["u_max"] = np.array(self.u_max)
        out.update({name: np.array(value, dtype=int) for name, value in self._static_kwargs().items()})
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> _Policy:
        """Rebuild a policy from :meth:`to_dict` output (checks the ``kind``)."""
        kind = str(np.asarray(data.get("kind", "")))
        if kind != cls.kind:
            raise ValueError(f"data describes a {kind!r} policy, expected {cls.kind!r}")
        missing = [name for name in (*cls._fields, "u_max", *cls._static) if name not in data]
        if missing:
            raise ValueError(f"policy data is missing {missing}")
        return cls(**{name: data[name] for name in (*cls._fields, *cls._static)}, u_max=data["u_max"])

    def save(self, path: str | Path) -> Path:
        """Write the policy to ``path`` (``.npz`` appended if missing): arrays + JSON metadata, no pickle."""
        arrays = {name: arr for name, arr in self.to_dict().items() if name != "kind"}
        return _io.save(path, type(self).__name__, arrays, {"kind": self.kind, "q": self.q, "m": self.m})

    @classmethod
    def load(cls, path: str | Path) -> _Policy:
        """Load a policy written by :meth:`save` (``path`` with or without ``.npz``)."""
        data, meta = _io.read(path, cls.__name__)
        _io.require(_io.resolve(path), data, meta, (*cls._fields, "u_max", *cls._static), ("kind",))
        try:
            return cls.from_dict({**data, "kind": meta["kind"]})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: the saved policy cannot be rebuilt ({exc})") from exc

    def __repr__(self) -> str:
        return f"{type(self).__name__}(q={self.q}, m={self.m}, u_max={np.asarray(self.u_max).tolist()})"



_apply = jax.jit(lambda policy, x: policy.jax_apply(x))
_moments = jax.jit(lambda policy, mean, cov: policy.jax_moments(mean, cov))


@jax.tree_util.register_pytree_node_class
class LinearPolicy(_Policy):
    """Linear policy squashed by a sine: ``u = u_max * sin(K x_tr + b)`` (pilco-matlab ``conlin`` + ``gSin``).

    Parameters
    ----------
    K : array_like [m, q]
        Gain on the augmented state ``x_tr``.
    b : array_like [m]
        Offset.
    u_max : float or array_like [m]
        Positive saturation amplitudes (fixed, not learned).

    Notes
    -----
    A pytree with leaves ``(K, b)``; flat parameter order (:attr:`params`): ``[K.ravel() (row-major, m*q),
    b (m)]``.
    """

    kind: ClassVar[str] = "linear"
    _fields: ClassVar[tuple[str, ...]] = ("K", "b")

    def jax_v(self, x: Array) -> Array:
        return x @ jnp.asarray(self.K).T + self.b

    def jax_moments(self, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        return linear_moments(jnp.asarray(self.K), jnp.asarray(self.b), jnp.asarray(self.u_max), mean, cov)

    @classmethod
    def from_lq(cls, tracker: Any) -> LinearPolicy:
        """Small-signal equivalent of an LQ tracker ``u = clip(-K x_tr, -u_max, u_max)``.

        ``K_lin = -K / u_max`` (row-wise) and ``b = 0``, so ``u_max sin(K_lin x) = -K x + O(|x|^3)``.

        Parameters
        ----------
        tracker : object
            Anything with ``K`` [m, q] and ``u_max`` (positive float or [m]; ``None`` is rejected because the
            sine policy needs a saturation level).
        """
        K, u_max = _lq_law(tracker, "a sine-squashed LinearPolicy")
        return cls(-K / u_max[:, None], np.zeros(K.shape[0]), u_max)

    @classmethod
    def random(
        cls, q: int, m: int, u_max: object, rng: np.random.Generator, scale: float = 0.1
    ) -> LinearPolicy:
        """Random initialisation: ``K_ij ~ N(0, scale^2)``, ``b = 0``."""
        q, m = positive_int("q", q), positive_int("m", m)
        rng = check_rng("rng", rng)
        scale = _check_scale(scale)
        return cls(scale * rng.standard_normal((m, q)), np.zeros(m), u_max)


@jax.tree_util.register_pytree_node_class
class QuadraticPolicy(_Policy):
    """Quadratic policy squashed by a sine: ``u = u_max * sin(K x_tr + L z_tr + b)``.

    ``z_tr = [x_i x_j]_{i <= j}`` in row-major upper-triangle order (``numpy.triu_indices(q)``, see
    :func:`pairwise_indices`): ``(0,0), (0,1), ..., (0,q-1), (1,1), ..., (q-1,q-1)``.

    Parameters
    ----------
    K : array_like [m, q]
    L : array_like [m, q(q+1)/2]
    b : array_like [m]
    u_max : float or array_like [m]

    Notes
    -----
    A pytree with leaves ``(K, L, b)``; flat parameter order (:attr:`params`): ``[K.ravel() (m*q),
    L.ravel() (m*q(q+1)/2), b (m)]``, row-major. The moments of ``v`` are exact; the sine is applied to the
    moment-matched Gaussian ``v`` (see :func:`quadratic_moments`).
    """

    kind: ClassVar[str] = "quadratic"
    _fields: ClassVar[tuple[str, ...]] = ("K", "L", "b")

    def __init__(self, K: object, L: object, b: object, u_max: object) -> None:
        super().__init__(K, b, u_max)
        self.L = read_only_copy(as_array("L", L, (self.m, n_pairs(self.q))))

    def jax_v(self, x: Array) -> Array:
        return x @ jnp.asarray(self.K).T + pairwise_products(x) @ jnp.asarray(self.L).T + self.b

    def jax_moments(self, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        return quadratic_moments(jnp.asarray(self.K), jnp.asarray(self.L), jnp.asarray(self.b),
                                 jnp.asarray(self.u_max), mean, cov)

    @numpy_api
    def v_moments(self, mean: object, cov: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact ``(E[v] [m], cov(v) [m, m], cov(x_tr, v) [q, m])`` of the pre-sine signal ``v``."""
        return _v_moments(self, *self._check_gaussian(mean, cov))

    @classmethod
    def from_linear(cls, policy: LinearPolicy) -> QuadraticPolicy:
        """The quadratic policy equal to ``policy`` (``L = 0``), e.g. to warm-start from an LQ gain."""
        if not isinstance(policy, LinearPolicy):
            raise TypeError(f"policy must be a LinearPolicy, got {type(policy).__name__}")
        return cls(policy.K, np.zeros((policy.m, n_pairs(policy.q))), policy.b, policy.u_max)

    @classmethod
    def random(
        cls, q: int, m: int, u_max: object, rng: np.random.Generator, scale: float = 0.1
    ) -> QuadraticPolicy:
        """Random initialisation: ``K_ij, L_ij ~ N(0, scale^2)``, ``b = 0``."""
        q, m = positive_int("q", q), positive_int("m", m)
        rng = check_rng("rng", rng)
        scale = _check_scale(scale)
        K = scale * rng.standard_normal((m, q))
        L = scale * rng.standard_normal((m, n_pairs(q)))
        return cls(K, L, np.zeros(m), u_max)


class _ClippedPolicy(_Policy):
    """Shared part of the clipped policies: one input, ``u = clip(v, -u_max, u_max)``, and the moments of the
    clip of a Gaussian ``v`` (:func:`clip_moments`). The moments of two clipped inputs need the bivariate normal
    distribution, so these classes take one input."""

    def __init__(self, K: object, b: object, u_max: object) -> None:
        super().__init__(K, b, u_max)
        if self.m != 1:
            raise ValueError(f"{type(self).__name__} takes one input, K has m = {self.m} rows")

    def jax_apply(self, x: Array) -> Array:
        """Pure ``u = clip(v(x), -u_max, u_max)`` for ``x`` [..., q] -> [..., 1]."""
        u_max = jnp.asarray(self.u_max)
        return jnp.clip(self.jax_v(x), -u_max, u_max)

    def _clip(self, mean_v: Array, var_v: Array, cov_xv: Array) -> tuple[Array, Array, Array]:
        """``(M [1], S [1, 1], C [q, 1])`` of the clip of ``v ~ N(mean_v, var_v)`` with ``cov(x_tr, v) = cov_xv``."""
        M, S, Z = clip_moments(mean_v, var_v, jnp.asarray(self.u_max)[0])
        return M[None], S[None, None], cov_xv * Z


@jax.tree_util.register_pytree_node_class
class SaturatedLinearPolicy(_ClippedPolicy):
    """Linear policy clipped at the input bound: ``u = clip(K x_tr + b, -u_max, u_max)``, one input.

    The form of an LQ tracker with an input bound (:meth:`from_lq` is that tracker exactly). Its Gaussian
    moments are exact (:func:`clip_moments`); their gradient is continuous but, unlike the sine's, falls to 0
    where the bound is active with probability 1.

    Parameters
    ----------
    K : array_like [1, q]
        Gain on the augmented state ``x_tr``, in units of the input.
    b : array_like [1]
        Offset.
    u_max : float or array_like [1]
        Positive input bound (fixed, not learned).

    Notes
    -----
    A pytree with leaves ``(K, b)``; flat parameter order (:attr:`params`): ``[K.ravel() (q), b (1)]``.
    """

    kind: ClassVar[str] = "saturated"
    _fields: ClassVar[tuple[str, ...]] = ("K", "b")
    jax_v = LinearPolicy.jax_v

    def jax_moments(self, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        K = jnp.asarray(self.K)
        cov_xv = cov @ K.T  # [q, 1]
        return self._clip(K[0] @ mean + self.b[0], K[0] @ cov_xv[:, 0], cov_xv)

    @classmethod
    def from_lq(cls, tracker: Any) -> SaturatedLinearPolicy:
        """The LQ tracker ``u = clip(-K x_tr, -u_max, u_max)`` itself: ``K_sat = -K``, ``b = 0``.

        Parameters
        ----------
        tracker : object
            Anything with ``K`` [1, q] and a positive ``u_max`` (``None`` is rejected: the policy needs a bound).
        """
        K, u_max = _lq_law(tracker, "a SaturatedLinearPolicy")
        return cls(-K, np.zeros(K.shape[0]), u_max)

    @classmethod
    def from_sine(cls, policy: LinearPolicy) -> SaturatedLinearPolicy:
        """The clipped policy with the small-signal gain of a sine policy: ``K_sat = u_max K``, ``b_sat = u_max b``."""
        if not isinstance(policy, LinearPolicy):
            raise TypeError(f"policy must be a LinearPolicy, got {type(policy).__name__}")
        u_max = np.asarray(policy.u_max, dtype=float)
        return cls(u_max[:, None] * np.asarray(policy.K), u_max * np.asarray(policy.b), u_max)

    @classmethod
    def random(
        cls, q: int, m: int, u_max: object, rng: np.random.Generator, scale: float = 0.1
    ) -> SaturatedLinearPolicy:
        """Random initialisation: ``K_ij ~ N(0, (scale u_max)^2)``, ``b = 0`` (``m`` must be 1)."""
        return cls.from_sine(LinearPolicy.random(q, m, u_max, rng, scale))


@jax.tree_util.register_pytree_node_class
class SaturatedQuadraticPolicy(_ClippedPolicy):
    """Quadratic policy clipped at the input bound: ``u = clip(K x_tr + L z_tr + b, -u_max, u_max)``, one input.

    ``z_tr`` as in :class:`QuadraticPolicy`. The moments of ``v`` are exact (:func:`quadratic_v_moments`); the
    clip is applied to the moment-matched Gaussian ``v`` (:func:`clip_moments`), as the sine is in
    :class:`QuadraticPolicy`.

    Parameters
    ----------
    K : array_like [1, q]
    L : array_like [1, q(q+1)/2]
    b : array_like [1]
    u_max : float or array_like [1]

    Notes
    -----
    A pytree with leaves ``(K, L, b)``; flat parameter order (:attr:`params`): ``[K.ravel(), L.ravel(), b]``.
    """

    kind: ClassVar[str] = "saturated-quadratic"
    _fields: ClassVar[tuple[str, ...]] = ("K", "L", "b")

    jax_v = QuadraticPolicy.jax_v

    def __init__(self, K: object, L: object, b: object, u_max: object) -> None:
        super().__init__(K, b, u_max)
        self.L = read_only_copy(as_array("L", L, (self.m, n_pairs(self.q))))

    def jax_moments(self, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        mean_v, cov_v, cov_xv = quadratic_v_moments(jnp.asarray(self.K), jnp.asarray(self.L), jnp.asarray(self.b),
                                                    mean, cov)
        return self._clip(mean_v[0], cov_v[0, 0], cov_xv)

    @classmethod
    def from_linear(cls, policy: SaturatedLinearPolicy) -> SaturatedQuadraticPolicy:
        """The clipped quadratic policy equal to a clipped linear one (``L = 0``), e.g. the LQ law."""
        if not isinstance(policy, SaturatedLinearPolicy):
            raise TypeError(f"policy must be a SaturatedLinearPolicy, got {type(policy).__name__}")
        return cls(policy.K, np.zeros((1, n_pairs(policy.q))), policy.b, policy.u_max)


class _NestedClippedPolicy(_ClippedPolicy):
    """Shared part of the nested policies: the inner clip ``clip(G x_tr[inner], -c, c)``, ``c = exp(log_c)``, with
    ``G`` [1, len(inner)] on the entries ``inner`` of ``x_tr`` (static)."""

    def __init__(self, K: object, b: object, u_max: object, inner: object, G: object, log_c: object) -> None:
        super().__init__(K, b, u_max)
        self.inner = tuple(range(self.q)) if inner is None else _check_inner(inner, self.q)
        self.G = read_only_copy(as_array("G", G, (1, len(self.inner))))
        log_c = as_vector("log_c", log_c, 1)
        if not np.all(np.isfinite(log_c)):
            raise ValueError(f"log_c must be finite, got {log_c.tolist()}")
        self.log_c = read_only_copy(log_c)

    @property
    def c(self) -> float:
        """The inner bound ``exp(log_c)``."""
        return float(np.exp(np.asarray(self.log_c)[0]))

    def _inner_clip(self, x: Array) -> Array:
        """Pure ``clip(G x[..., inner], -c, c)`` for ``x`` [..., q] -> [..., 1]."""
        c = jnp.exp(self.log_c)
        return jnp.clip(x[..., np.asarray(self.inner)] @ jnp.asarray(self.G).T, -c, c)


def _inner_gaussian(g: Array, inner: tuple[int, ...], mean: Array, cov: Array) -> tuple[Array, Array, Array]:
    """``(E[w], var(w), cov(x, w) [q])`` of ``w = g x[inner]`` for ``x ~ N(mean, cov)``."""
    idx = np.asarray(inner)
    cov_xw = cov[:, idx] @ g
    return g @ mean[idx], g @ cov_xw[idx], cov_xw


@jax.tree_util.register_pytree_node_class
class NestedSaturatedPolicy(_NestedClippedPolicy):
    r"""Nested saturation, one input: ``u = clip(K x_tr + clip(G x_tr, -c, c) + b, -u_max, u_max)``.

    ``G`` acts on the entries ``inner`` of ``x_tr`` only (``G x_tr`` stands for ``G x_tr[inner]``). The inner clip
    bounds what that part of the law (on a cart: its position, velocity and the preview) can ask of the input,
    so that the rest (``K``, the pole) keeps at least ``u_max - c`` of it after a large reference move; inside
    both bounds it is a linear law. :meth:`from_linear` splits a clipped linear law, such as an LQ tracker's,
    into the two parts. ``c = exp(log_c)`` is learned with the gains.

    Moments for ``x_tr ~ N(mean, cov)``: ``w = G x_tr`` is Gaussian, so the moments of ``clip(w, ±c)`` and its
    covariance with ``x_tr`` (``cov G^T P(|w| < c)``, Stein's lemma) are exact, and so are the mean and variance
    of ``v = K x_tr + clip(w, ±c) + b`` and ``cov(x_tr, v)``; the outer clip is applied to the moment-matched
    Gaussian ``v`` (:func:`clip_moments`), as in :class:`SaturatedQuadraticPolicy`.

    Parameters
    ----------
    K : array_like [1, q]
        Gain outside the inner clip.
    G : array_like [1, len(inner)]
        Gain inside it, on ``x_tr[inner]``.
    b : array_like [1]
        Offset.
    log_c : array_like [1]
        Log of the inner bound ``c`` (in units of the input).
    u_max : float or array_like [1]
        Positive input bound (fixed, not learned).
    inner : sequence of int, optional
        Distinct entries of ``x_tr`` that ``G`` acts on, in increasing order (static); all of them by default.

    Notes
    -----
    A pytree with leaves ``(K, G, b, log_c)`` and static ``(u_max, inner)``; flat parameter order
    (:attr:`params`): ``[K.ravel() (q), G.ravel() (len(inner)), b (1), log_c (1)]``.
    """

    kind: ClassVar[str] = "nested-saturated"
    _fields: ClassVar[tuple[str, ...]] = ("K", "G", "b", "log_c")
    _static: ClassVar[tuple[str, ...]] = ("inner",)

    def __init__(self, K: object, G: object, b: object, log_c: object, u_max: object,
                 inner: object = None) -> None:
        super().__init__(K, b, u_max, inner, G, log_c)

    def jax_v(self, x: Array) -> Array:
        return x @ jnp.asarray(self.K).T + self._inner_clip(x) + self.b

    def jax_moments(self, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        K = jnp.asarray(self.K)[0]
        mean_w, var_w, cov_xw = _inner_gaussian(jnp.asarray(self.G)[0], self.inner, mean, cov)
        M_w, S_w, Z_w = clip_moments(mean_w, var_w, jnp.exp(self.log_c[0]))
        cov_xk = cov @ K
        cov_xv = cov_xk + Z_w * cov_xw
        var_v = K @ cov_xk + S_w + 2.0 * Z_w * (K @ cov_xw)
        return self._clip(K @ mean + M_w + self.b[0], var_v, cov_xv[:, None])

    @classmethod
    def from_linear(cls, policy: SaturatedLinearPolicy, inner: object,
                    c: float | None = None) -> NestedSaturatedPolicy:
        """Split a clipped linear policy (e.g. an LQ law) into the nested form.

        Parameters
        ----------
        policy : SaturatedLinearPolicy
        inner : sequence of int
            Entries of ``x_tr`` (distinct, increasing) whose gains go inside the inner clip (``G``); the others
            stay in ``K``.
        c : float, optional
            Inner bound; half the input bound by default.

        Returns
        -------
        NestedSaturatedPolicy
            Equal to ``policy`` wherever ``|G x_tr[inner]| <= c``.
        """
        if not isinstance(policy, SaturatedLinearPolicy):
            raise TypeError(f"policy must be a SaturatedLinearPolicy, got {type(policy).__name__}")
        inner = list(_check_inner(inner, policy.q))
        u_max = float(np.asarray(policy.u_max)[0])
        c = 0.5 * u_max if c is None else float(c)
        if not (np.isfinite(c) and c > 0):
            raise ValueError(f"c must be positive, got {c}")
        K = np.array(policy.K)
        K[0, inner] = 0.0
        return cls(K, policy.K[:, inner], policy.b, [np.log(c)], policy.u_max, inner=inner)


@jax.tree_util.register_pytree_node_class
class NestedQuadraticPolicy(_NestedClippedPolicy):
    r"""Nested saturation with quadratic terms, one input:
    ``u = clip(K x_tr + L z_tr + clip(G x_tr[inner], -c, c) + b, -u_max, u_max)``.

    :class:`NestedSaturatedPolicy` with the pairwise products ``z_tr`` of :class:`QuadraticPolicy` added outside
    the inner clip; ``L = 0`` is the nested linear law (:meth:`from_nested`).

    Moments for ``x_tr ~ N(mean, cov)``: the mean and variance of ``v`` and ``cov(x_tr, v)`` are exact
    (:func:`nested_quadratic_v_moments`); the outer clip is applied to the moment-matched Gaussian ``v``
    (:func:`clip_moments`), as in :class:`SaturatedQuadraticPolicy`.

    Parameters
    ----------
    K : array_like [1, q]
        Gain outside the inner clip.
    L : array_like [1, q(q+1)/2]
        Weights of the pairwise products ``z_tr`` (outside the inner clip).
    G : array_like [1, len(inner)]
        Gain inside the inner clip, on ``x_tr[inner]``.
    b : array_like [1]
        Offset.
    log_c : array_like [1]
        Log of the inner bound ``c`` (in units of the input).
    u_max : float or array_like [1]
        Positive input bound (fixed, not learned).
    inner : sequence of int, optional
        Distinct entries of ``x_tr`` that ``G`` acts on, in increasing order (static); all of them by default.

    Notes
    -----
    A pytree with leaves ``(K, L, G, b, log_c)`` and static ``(u_max, inner)``; flat parameter order
    (:attr:`params`): ``[K.ravel() (q), L.ravel() (q(q+1)/2), G.ravel() (len(inner)), b (1), log_c (1)]``.
    """

    kind: ClassVar[str] = "nested-quadratic"
    _fields: ClassVar[tuple[str, ...]] = ("K", "L", "G", "b", "log_c")
    _static: ClassVar[tuple[str, ...]] = ("inner",)

    def __init__(self, K: object, L: object, G: object, b: object, log_c: object, u_max: object,
                 inner: object = None) -> None:
        super().__init__(K, b, u_max, inner, G, log_c)
        self.L = read_only_copy(as_array("L", L, (1, n_pairs(self.q))))

    def jax_v(self, x: Array) -> Array:
        return x @ jnp.asarray(self.K).T + pairwise_products(x) @ jnp.asarray(self.L).T + self._inner_clip(x) + self.b

    def jax_moments(self, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        mean_v, var_v, cov_xv = nested_quadratic_v_moments(
            jnp.asarray(self.K), jnp.asarray(self.L), jnp.asarray(self.G), jnp.asarray(self.b),
            jnp.exp(self.log_c[0]), self.inner, mean, cov)
        return self._clip(mean_v, var_v, cov_xv[:, None])

    @classmethod
    def from_nested(cls, policy: NestedSaturatedPolicy) -> NestedQuadraticPolicy:
        """The nested quadratic policy equal to a nested linear one (``L = 0``)."""
        if not isinstance(policy, NestedSaturatedPolicy):
            raise TypeError(f"policy must be a NestedSaturatedPolicy, got {type(policy).__name__}")
        return cls(policy.K, np.zeros((1, n_pairs(policy.q))), policy.G, policy.b, policy.log_c, policy.u_max,
                   inner=policy.inner)

    @classmethod
    def from_linear(cls, policy: SaturatedLinearPolicy, inner: object,
                    c: float | None = None) -> NestedQuadraticPolicy:
        """Split a clipped linear policy into the nested form with ``L = 0`` (see
        :meth:`NestedSaturatedPolicy.from_linear`)."""
        return cls.from_nested(NestedSaturatedPolicy.from_linear(policy, inner, c))


def nested_quadratic_v_moments(K: Array, L: Array, G: Array, b: Array, c: Array, inner: tuple[int, ...],
                               mean: Array, cov: Array) -> tuple[Array, Array, Array]:
    r"""Exact mean and variance of ``v = K x + L z(x) + clip(G x[inner], -c, c) + b`` and ``cov(x, v)`` for
    ``x ~ N(mean, cov)``.

    With ``w = G x[inner]`` (Gaussian, std ``s``), ``f = clip(w, -c, c)`` and ``q = K x + L z(x) + b``
    (moments from :func:`quadratic_v_moments`), ``var(v) = var(q) + var(f) + 2 cov(q, f)`` and
    ``cov(x, v) = cov(x, q) + P(|w| < c) cov(x, w)`` (Stein's lemma). Writing
    ``x = mean + cov(x, w) t / s + e`` with ``t = (w - E w) / s`` standard normal and ``e`` independent of ``t``,
    and ``L z(x) = x^T A x`` (symmetric ``A``), Stein's lemma gives

    .. math:: cov(q, f) = P(|w| < c)\, cov(w, q) + \frac{cov(x, w)^T A\, cov(x, w)}{s} (\phi(\alpha) - \phi(\beta)),

    with :math:`\alpha = (-c - E w) / s`, :math:`\beta = (c - E w) / s` (the second term is
    :math:`g^T A g\, cov(t^2, f)` with :math:`g = cov(x, w) / s` and :math:`cov(t^2, f) = s E[t 1_{|w| < c}]`).

    Parameters
    ----------
    K : Array [1, q]
    L : Array [1, q(q+1)/2]
    G : Array [1, len(inner)]
    b : Array [1]
    c : Array []
        Positive inner bound.
    inner : tuple of int
        Entries of ``x`` that ``G`` acts on (static).
    mean : Array [q]
    cov : Array [q, q]

    Returns
    -------
    mean_v : Array []
    var_v : Array []
    cov_xv : Array [q]
    """
    idx = np.asarray(inner)
    mean_q, cov_q, cov_xq = quadratic_v_moments(K, L, b, mean, cov)
    g = G[0]
    mean_w, var_w, cov_xw = _inner_gaussian(g, inner, mean, cov)
    M_w, S_w, Z_w = clip_moments(mean_w, var_w, c)
    s = _floored_std(var_w)
    A = _symmetric_from_pairs(L, mean.shape[0])[0]
    tails = norm.pdf((-c - mean_w) / s) - norm.pdf((c - mean_w) / s)
    cov_qf = Z_w * (g @ cov_xq[idx, 0]) + (cov_xw @ A @ cov_xw) * tails / s
    var_v = cov_q[0, 0] + S_w + 2.0 * cov_qf
    return mean_q[0] + M_w, jnp.where(var_v >= 0.0, var_v, 0.0), cov_xq[:, 0] + Z_w * cov_xw


def _check_inner(inner: object, q: int) -> tuple[int, ...]:
    """``inner`` as a tuple of distinct increasing indices into ``x_tr`` [q] (at least one)."""
    idx = np.asarray(inner).ravel()
    if (idx.size == 0 or not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= q
            or np.any(np.diff(idx) <= 0)):
        raise ValueError(f"inner must be distinct increasing indices in [0, {q}), got {idx.tolist()}")
    return tuple(int(i) for i in idx)


_v_moments = jax.jit(lambda policy, mean, cov: quadratic_v_moments(
    jnp.asarray(policy.K), jnp.asarray(policy.L), jnp.asarray(policy.b), mean, cov))

#: any policy of the package
Policy = (LinearPolicy | QuadraticPolicy | SaturatedLinearPolicy | SaturatedQuadraticPolicy | NestedSaturatedPolicy
          | NestedQuadraticPolicy)

_KINDS: dict[str, type[_Policy]] = {cls.kind: cls for cls in
                                    (LinearPolicy, QuadraticPolicy, SaturatedLinearPolicy, SaturatedQuadraticPolicy,
                                     NestedSaturatedPolicy, NestedQuadraticPolicy)}
#: the policy classes, in the order of their kinds
POLICY_TYPES = tuple(_KINDS.values())


def _check_scale(scale: object) -> float:
    value = float(np.asarray(scale, dtype=float))
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"scale must be a finite non-negative float, got {scale}")
    return value


def policy_from_dict(data: dict[str, Any]) -> Policy:
    """Rebuild any of the policies from ``policy.to_dict()`` output (its ``kind`` says which)."""
    kind = str(np.asarray(data.get("kind", "")))
    if kind not in _KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; expected one of {sorted(_KINDS)}")
    return _KINDS[kind].from_dict(data)  # type: ignore[return-value]


def load_policy(path: str | Path) -> Policy:
    """Load a policy saved with ``policy.save(path)``, whichever kind it is."""
    _, meta = _io.read(path)
    if meta["class"] not in {cls.__name__ for cls in _KINDS.values()}:
        raise ValueError(f"{path} holds a {meta['class']!r}, not a policy")
    return _KINDS[str(meta.get("kind"))].load(path)  # type: ignore[return-value]
