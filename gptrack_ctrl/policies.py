"""Learned policies on the augmented state, ``u = u_max * sin(v)``, and their Gaussian moments.

Two policies (pilco-matlab's ``conlin``/``conQuad`` followed by ``gSin``):

- :class:`LinearPolicy`: ``v = K x_tr + b``;
- :class:`QuadraticPolicy`: ``v = K x_tr + L z_tr + b`` with ``z_tr`` the pairwise products
  ``x_i x_j`` (``i <= j``) in row-major upper-triangle order, i.e. the order of ``numpy.triu_indices(q)``:
  ``(0,0), (0,1), ..., (0,q-1), (1,1), (1,2), ..., (q-1,q-1)``.

For a Gaussian input ``x_tr ~ N(mean, cov)`` each policy returns ``(M, S, C)``: the mean ``E[u]`` [m], the
covariance ``cov(u)`` [m, m] and the input-output covariance ``C = cov(x_tr, u)`` [q, m] (not premultiplied by
``inv(cov)``, so singular input covariances are fine).

- Linear: ``v`` is exactly Gaussian, so the moments are exact.
- Quadratic: the mean and covariance of ``v`` and ``cov(x_tr, v)`` are exact (Gaussian fourth moments,
  Isserlis); ``v`` is then moment-matched by a Gaussian jointly Gaussian with ``x_tr`` (as in PILCO) and the
  sine moments are taken under that Gaussian.

The maths is written once as pure JAX functions (:func:`sin_moments`, :func:`linear_moments`,
:func:`quadratic_v_moments`, :func:`quadratic_moments`, :func:`pairwise_product_moments`), usable under
``jax.jit``/``jax.grad``/``jax.lax.scan``; call them with float64 inputs inside
``with jax.enable_x64(True):``. The policy classes add argument checks and numpy-facing methods, and the
flat-parameter entry points used by the propagation::

    with jax.enable_x64(True):
        theta = policy.jax_params()                       # flat float64 jnp vector, order of policy.params
        M, S, C = policy.jax_moments(theta, mean, cov)    # pure in (theta, mean, cov); differentiable
        u = policy.jax_apply(theta, x_tr)                 # pure policy evaluation
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import as_array, as_psd, as_vector, check_rng, positive_int

__all__ = [
    "LinearPolicy",
    "QuadraticPolicy",
    "linear_moments",
    "load_policy",
    "n_pairs",
    "pairwise_indices",
    "pairwise_product_moments",
    "pairwise_products",
    "policy_from_dict",
    "quadratic_moments",
    "quadratic_v_moments",
    "sin_moments",
]

Array = jax.Array
_FORMAT_VERSION = 1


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


def _linear_apply(K: Array, b: Array, u_max: Array, x: Array) -> Array:
    return u_max * jnp.sin(x @ K.T + b)


def _quadratic_apply(K: Array, L: Array, b: Array, u_max: Array, x: Array) -> Array:
    return u_max * jnp.sin(x @ K.T + pairwise_products(x) @ L.T + b)


_linear_apply_jit = jax.jit(_linear_apply)
_quadratic_apply_jit = jax.jit(_quadratic_apply)
_linear_moments_jit = jax.jit(linear_moments)
_quadratic_moments_jit = jax.jit(quadratic_moments)


# ---------------------------------------------------------------------------------------------------------
# Policy classes
# ---------------------------------------------------------------------------------------------------------


def _check_u_max(u_max: object, m: int) -> np.ndarray:
    if u_max is None:
        raise ValueError("u_max must be given (positive scalar or array of shape [m]); the sine policy "
                         "saturates at +-u_max")
    arr = np.asarray(u_max, dtype=float)
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    arr = as_vector("u_max", arr, m)
    if np.any(arr <= 0):
        raise ValueError(f"u_max must be positive, got {arr.tolist()}")
    return arr


def _to_numpy(value: Array) -> np.ndarray:
    return np.asarray(value, dtype=np.float64)


class _SinePolicy:
    """Shared machinery of the sine-squashed policies (parameters, checks, numpy wrappers, save/load)."""

    kind: ClassVar[str] = ""
    _fields: ClassVar[tuple[str, ...]] = ()

    def __init__(self, K: object, b: object, u_max: object) -> None:
        K_arr = as_array("K", K, (None, None))
        m, q = K_arr.shape
        if m < 1 or q < 1:
            raise ValueError(f"K must have shape [m, q] with m, q >= 1, got {list(K_arr.shape)}")
        self._K = K_arr.copy()
        self._b = as_vector("b", b, m).copy()
        self._u_max = _check_u_max(u_max, m)
        for arr in (self._K, self._b, self._u_max):
            arr.setflags(write=False)

    # --- shape and parameters -----------------------------------------------------------------------
    @property
    def q(self) -> int:
        """Input dimension (augmented state ``x_tr``)."""
        return int(self._K.shape[1])

    @property
    def m(self) -> int:
        """Number of inputs."""
        return int(self._K.shape[0])

    @property
    def K(self) -> np.ndarray:
        """Linear gain [m, q] (read-only)."""
        return self._K

    @property
    def b(self) -> np.ndarray:
        """Offset [m] (read-only)."""
        return self._b

    @property
    def u_max(self) -> np.ndarray:
        """Saturation amplitudes [m] (read-only; not a learned parameter)."""
        return self._u_max

    @property
    def n_params(self) -> int:
        """Length of the flat parameter vector."""
        return sum(int(np.prod(shape)) for shape in self._shapes().values())

    def _shapes(self) -> dict[str, tuple[int, ...]]:
        raise NotImplementedError

    def _arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in self._fields}

    @property
    def params(self) -> np.ndarray:
        """Flat parameter vector (float64 copy); the order is given in the class docstring."""
        return np.concatenate([arr.ravel() for arr in self._arrays().values()])

    def unpack(self, theta: Array) -> dict[str, Array]:
        """Split a flat parameter vector (numpy or traced jnp) into named arrays of this policy's shapes."""
        out: dict[str, Array] = {}
        start = 0
        for name, shape in self._shapes().items():
            size = int(np.prod(shape))
            out[name] = theta[start:start + size].reshape(shape)
            start += size
        return out

    def _check_theta(self, theta: object) -> np.ndarray:
        return as_vector("theta", theta, self.n_params)

    def with_params(self, theta: object) -> _SinePolicy:
        """Return a new policy of the same structure and ``u_max`` with parameters ``theta`` [n_params]."""
        parts = self.unpack(self._check_theta(theta))
        return type(self)(**parts, u_max=self._u_max)

    def jax_params(self) -> Array:
        """The flat parameters as a float64 ``jax.Array`` (for ``jax.grad`` with respect to ``theta``)."""
        with jax.enable_x64(True):
            return jnp.asarray(self.params, dtype=jnp.float64)

    # --- pure JAX entry points ---------------------------------------------------------------------
    def jax_apply(self, theta: Array, x: Array) -> Array:
        """Pure ``u = policy_theta(x)`` for ``x`` [..., q] -> [..., m]; call under ``jax.enable_x64``."""
        raise NotImplementedError

    def jax_moments(self, theta: Array, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        """Pure ``(M [m], S [m, m], C [q, m])`` of ``u`` for ``x_tr ~ N(mean, cov)``, as functions of theta.

        ``theta`` is a flat vector in :attr:`params` order; structure and ``u_max`` are constants of
        ``self``. Jit-able, differentiable in all three arguments, safe inside ``jax.lax.scan``. Call under
        ``with jax.enable_x64(True):``.
        """
        raise NotImplementedError

    # --- numpy-facing methods ------------------------------------------------------------------------
    def _check_x(self, x_tr: object) -> np.ndarray:
        if np.ndim(x_tr) == 2:
            return as_array("x_tr", x_tr, (None, self.q))
        return as_array("x_tr", x_tr, (self.q,))

    def _check_gaussian(self, mean: object, cov: object) -> tuple[np.ndarray, np.ndarray]:
        return as_vector("mean", mean, self.q), as_psd("cov", cov, self.q)

    def __call__(self, x_tr: object) -> np.ndarray:
        """Policy output ``u`` [m] for ``x_tr`` [q], or [N, m] for a batch [N, q]."""
        raise NotImplementedError

    def moments(self, mean: object, cov: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Moments ``(M [m], S [m, m], C [q, m])`` of ``u`` for ``x_tr ~ N(mean [q], cov [q, q])``.

        ``C = cov(x_tr, u)`` (not premultiplied by ``inv(cov)``).
        """
        raise NotImplementedError

    # --- persistence --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain description: ``{"kind": str, "u_max": array, <parameter arrays>}`` (copies)."""
        out: dict[str, Any] = {"kind": self.kind}
        out.update({name: np.array(arr) for name, arr in self._arrays().items()})
        out["u_max"] = np.array(self._u_max)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> _SinePolicy:
        """Rebuild a policy from :meth:`to_dict` output (checks the ``kind``)."""
        kind = str(np.asarray(data.get("kind", "")))
        if kind != cls.kind:
            raise ValueError(f"data describes a {kind!r} policy, expected {cls.kind!r}")
        missing = [name for name in (*cls._fields, "u_max") if name not in data]
        if missing:
            raise ValueError(f"policy data is missing {missing}")
        return cls(**{name: data[name] for name in cls._fields}, u_max=data["u_max"])

    def save(self, path: str | Path) -> Path:
        """Write the policy to ``path`` (``.npz`` appended if missing): arrays + JSON metadata, no pickle."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        meta = json.dumps({"kind": self.kind, "format": _FORMAT_VERSION, "q": self.q, "m": self.m})
        arrays = {name: arr for name, arr in self.to_dict().items() if name != "kind"}
        np.savez(path, meta=np.array(meta), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> _SinePolicy:
        """Load a policy written by :meth:`save` (``cls`` must match the stored kind)."""
        policy = load_policy(path)
        if not isinstance(policy, cls):
            raise ValueError(f"{path} holds a {policy.kind!r} policy, expected {cls.kind!r}")
        return policy

    def __repr__(self) -> str:
        return f"{type(self).__name__}(q={self.q}, m={self.m}, u_max={self._u_max.tolist()})"


class LinearPolicy(_SinePolicy):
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
    Flat parameter order (:attr:`params`): ``[K.ravel() (row-major, m*q), b (m)]``.
    """

    kind: ClassVar[str] = "linear"
    _fields: ClassVar[tuple[str, ...]] = ("K", "b")

    def _shapes(self) -> dict[str, tuple[int, ...]]:
        return {"K": (self.m, self.q), "b": (self.m,)}

    def jax_apply(self, theta: Array, x: Array) -> Array:
        p = self.unpack(theta)
        return _linear_apply(p["K"], p["b"], jnp.asarray(self._u_max), x)

    def jax_moments(self, theta: Array, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        p = self.unpack(theta)
        return linear_moments(p["K"], p["b"], jnp.asarray(self._u_max), mean, cov)

    def __call__(self, x_tr: object) -> np.ndarray:
        x = self._check_x(x_tr)
        with jax.enable_x64(True):
            return _to_numpy(_linear_apply_jit(self._K, self._b, self._u_max, x))

    def moments(self, mean: object, cov: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mu, s = self._check_gaussian(mean, cov)
        with jax.enable_x64(True):
            M, S, C = _linear_moments_jit(self._K, self._b, self._u_max, mu, s)
            return _to_numpy(M), _to_numpy(S), _to_numpy(C)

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
        K = as_array("tracker.K", getattr(tracker, "K", None), (None, None))
        if getattr(tracker, "u_max", None) is None:
            raise ValueError("tracker.u_max is None: design the LQ tracker with u_max (e.g. plant.u_max) "
                             "to map it to a sine-squashed LinearPolicy")
        u_max = _check_u_max(tracker.u_max, K.shape[0])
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


class QuadraticPolicy(_SinePolicy):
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
    Flat parameter order (:attr:`params`): ``[K.ravel() (m*q), L.ravel() (m*q(q+1)/2), b (m)]``,
    row-major. The moments of ``v`` are exact; the sine is applied to the moment-matched Gaussian ``v``
    (see :func:`quadratic_moments`).
    """

    kind: ClassVar[str] = "quadratic"
    _fields: ClassVar[tuple[str, ...]] = ("K", "L", "b")

    def __init__(self, K: object, L: object, b: object, u_max: object) -> None:
        super().__init__(K, b, u_max)
        self._L = as_array("L", L, (self.m, n_pairs(self.q))).copy()
        self._L.setflags(write=False)

    @property
    def L(self) -> np.ndarray:
        """Weights on the pairwise products [m, q(q+1)/2] (read-only)."""
        return self._L

    def _shapes(self) -> dict[str, tuple[int, ...]]:
        return {"K": (self.m, self.q), "L": (self.m, n_pairs(self.q)), "b": (self.m,)}

    def jax_apply(self, theta: Array, x: Array) -> Array:
        p = self.unpack(theta)
        return _quadratic_apply(p["K"], p["L"], p["b"], jnp.asarray(self._u_max), x)

    def jax_moments(self, theta: Array, mean: Array, cov: Array) -> tuple[Array, Array, Array]:
        p = self.unpack(theta)
        return quadratic_moments(p["K"], p["L"], p["b"], jnp.asarray(self._u_max), mean, cov)

    def __call__(self, x_tr: object) -> np.ndarray:
        x = self._check_x(x_tr)
        with jax.enable_x64(True):
            return _to_numpy(_quadratic_apply_jit(self._K, self._L, self._b, self._u_max, x))

    def moments(self, mean: object, cov: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mu, s = self._check_gaussian(mean, cov)
        with jax.enable_x64(True):
            M, S, C = _quadratic_moments_jit(self._K, self._L, self._b, self._u_max, mu, s)
            return _to_numpy(M), _to_numpy(S), _to_numpy(C)

    def v_moments(self, mean: object, cov: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact ``(E[v] [m], cov(v) [m, m], cov(x_tr, v) [q, m])`` of the pre-sine signal ``v``."""
        mu, s = self._check_gaussian(mean, cov)
        with jax.enable_x64(True):
            out = _quadratic_v_moments_jit(self._K, self._L, self._b, mu, s)
            return tuple(_to_numpy(a) for a in out)  # type: ignore[return-value]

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


_quadratic_v_moments_jit = jax.jit(quadratic_v_moments)

_KINDS: dict[str, type[_SinePolicy]] = {"linear": LinearPolicy, "quadratic": QuadraticPolicy}


def _check_scale(scale: object) -> float:
    value = float(np.asarray(scale, dtype=float))
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"scale must be a finite non-negative float, got {scale}")
    return value


def policy_from_dict(data: dict[str, Any]) -> LinearPolicy | QuadraticPolicy:
    """Rebuild a :class:`LinearPolicy` or :class:`QuadraticPolicy` from ``policy.to_dict()`` output."""
    kind = str(np.asarray(data.get("kind", "")))
    if kind not in _KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; expected one of {sorted(_KINDS)}")
    return _KINDS[kind].from_dict(data)  # type: ignore[return-value]


def load_policy(path: str | Path) -> LinearPolicy | QuadraticPolicy:
    """Load a policy saved with ``policy.save(path)`` (npz + JSON metadata; no pickle)."""
    with np.load(Path(path), allow_pickle=False) as npz:
        meta = json.loads(str(npz["meta"]))
        if meta.get("format") != _FORMAT_VERSION:
            raise ValueError(f"{path}: unsupported policy file format {meta.get('format')!r}")
        data: dict[str, Any] = {name: npz[name] for name in npz.files if name != "meta"}
    data["kind"] = meta["kind"]
    return policy_from_dict(data)
