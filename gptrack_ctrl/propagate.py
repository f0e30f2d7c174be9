r"""Belief propagation over the augmented state and the H-step expected cost with its exact gradient.

One step maps :math:`p(x^{tr}_k) = N(\mu, \Sigma)`, :math:`x^{tr} = [x; x^r]`, to :math:`p(x^{tr}_{k+1})`
(Hall et al. 2011, Sec. III-B):

1. policy moments: :math:`p(u_k)` and :math:`\operatorname{cov}(x^{tr}_k, u_k)`; when the policy sees a noisy
   state, :math:`u_k = \pi(x^{tr}_k + v_k)` with :math:`v_k \sim N(0, \operatorname{diag}(\sigma_v^2))` on the
   plant states (pilco-matlab's propagation, with the GP noise variances as :math:`\sigma_v^2`), the moments
   are taken at :math:`\Sigma_v = \Sigma + \operatorname{diag}(\sigma_v^2, 0)` and
   :math:`\operatorname{cov}(x^{tr}, u) = \Sigma \Sigma_v^{-1} \operatorname{cov}(x^{tr} + v, u)`, exact for any
   policy because :math:`E[x^{tr} \mid x^{tr} + v]` is linear;
2. GP moment matching at the Gaussian input :math:`z = P (x_k, u_k)` (``P`` selects the states the GP
   sees): :math:`\Delta_k = x_{k+1} - x_k` with
   :math:`V = \operatorname{cov}((x, u))^{-1} \operatorname{cov}((x, u), \Delta) = P^T V_z`, since
   :math:`\Delta` depends on :math:`(x, u)` only through :math:`z`;
   :math:`x_{k+1} = x_k + \Delta_k + w_k`, :math:`w_k \sim N(0, \operatorname{diag}(\sigma_n^2))`; a perturbed
   model of the ensemble used for robust policy search scales the increment per state,
   :math:`\Delta_k \to \operatorname{diag}(d)\,\Delta_k` (mean :math:`d \circ M`, covariance
   :math:`D S D`, :math:`V \to V D`);
3. Kalman predict of the preview state :math:`x^r_{k+1} = A_r x^r_k + B_r n_k`;
4. cross-covariances by conditional independence: :math:`\Delta \perp x^r \mid (x, u)` gives
   :math:`\operatorname{cov}(x^r, \Delta) = \operatorname{cov}(x^r, (x, u))\,V`, hence
   :math:`\operatorname{cov}(x_{k+1}, x^r_{k+1}) = (\Sigma_{x r} + V^T \operatorname{cov}((x,u), x^r))A_r^T`
   (the new reference noise is independent of everything).

Step 3 is :func:`gptrack_ctrl.gaussian.linear_predict`, the predict of
:meth:`gptrack_ctrl.reference.LinearReference.predict`, and step 4 is
:func:`gptrack_ctrl.gaussian.conditional_cross_cov`: the learned and the classical side share the reference's
Kalman propagation.

The objective is :math:`V(\psi) = \sum_{k=1}^{H} E[c(x^{tr}_k)]`, plus
:math:`\rho \sum_{k=0}^{H-1} E[u_k^\top u_k] = \rho \sum_k (\|\mu_{u,k}\|^2 + \operatorname{tr}\Sigma_{u,k})` with an
input weight :math:`\rho > 0` (from the policy moments of step 1, the same noisy-state moments when the
policy sees a noisy state). Its gradient with respect to the policy
comes from JAX reverse mode through a ``lax.scan`` over the H steps. Policies, costs and the GP factors are
pytrees, so the propagation is four module-level jitted functions of them (value, value and gradient,
trajectory, one step): XLA compiles once per structure and shape (policy kind, ``u_max``, cost kind, H, state and
preview sizes, padded GP size) and every number, weights included, is data. No step is
checkpointed: the GP moments keep no N x N residual (see :mod:`gptrack_ctrl.gp.moments`, "Speed"), so the stored
residuals are small, and recomputing each step in the reverse pass would only cost time. The data-only pair
weights of the GP are formed once per model (``GPModel.pair_weights``) and passed in as data: formed inside
the call, they would add an ``E(E+1)/2 x N x N`` buffer to the call's scratch memory.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._checks import as_nonnegative, as_psd, as_vector, nonnegative_float, positive_int
from ._numpy_api import float64
from .costs import SaturatingCost, StageCost
from .gaussian import conditional_cross_cov, joint, linear_predict, symmetrize
from .gp import GPFactors, GPModel, pair_weights
from .gp import moments as gp_moments
from .policies import POLICY_TYPES, Policy
from .reference import LinearReference


class Belief(NamedTuple):
    """Gaussian belief ``N(mean [q], cov [q, q])`` over the augmented state."""

    mean: jax.Array
    cov: jax.Array


class Problem(NamedTuple):
    """The non-differentiated data of one propagation: GP factors, GP input map, the preview model, the
    variance [q] of the noise on the policy's input (``None``: the policy sees the true augmented state), the
    weight of the expected input energy in the stage cost (``None``: no input term), the per-state scale
    [n] of the GP's predicted increment (``None``: the GP as it is) and the GP's pair weights
    (``GPModel.pair_weights``; ``None``: formed from the factors in each call)."""

    factors: GPFactors
    P: np.ndarray
    A_r: np.ndarray
    B_r: np.ndarray
    obs_var: np.ndarray | None = None
    input_weight: np.float64 | None = None
    delta_scale: np.ndarray | None = None
    weights: jax.Array | None = None


def noisy_policy_moments(policy: Policy, mean: jax.Array, cov: jax.Array,
                         obs_var: jax.Array | None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pure ``(M, S, C = cov(x_tr, u))`` of ``u = policy(x_tr + v)``, ``v ~ N(0, diag(obs_var))`` independent of
    ``x_tr ~ N(mean, cov)``; ``obs_var=None`` is the noise-free ``policy.jax_moments``.

    ``C = cov C_v^{-1} cov(x_tr + v, u)`` with ``C_v = cov + diag(obs_var)``. A tiny jitter keeps the solve
    defined when ``C_v`` is singular (a deterministic preview component), whose covariance with ``u`` is then 0.
    """
    if obs_var is None:
        return policy.jax_moments(mean, cov)
    cov_v = cov + jnp.diag(obs_var)
    M, S, C_v = policy.jax_moments(mean, cov_v)
    jitter = 1e-12 * (jnp.trace(cov_v) / cov_v.shape[0] + 1.0)
    return M, S, cov @ jnp.linalg.solve(cov_v + jitter * jnp.eye(cov_v.shape[0]), C_v)


def propagate_step(policy: Policy, belief: Belief, problem: Problem) -> Belief:
    """One step ``p(x_tr_k) -> p(x_tr_{k+1})`` (pure JAX; see the module docstring).

    Parameters
    ----------
    policy : Policy
        Any of the policies of :mod:`gptrack_ctrl.policies`, concrete or traced (a pytree).
    belief : Belief
        ``p(x_tr_k)``.
    problem : Problem
        Its GP gives the plant state dimension ``n`` (the first ``n`` entries of ``x_tr``); without
        ``problem.weights`` the GP's pair weights are formed here.

    Returns
    -------
    Belief
        ``p(x_tr_{k+1})``.
    """
    mu, Sigma = belief
    n = problem.factors.noise_var.shape[0]
    Mu, Su, Cu = noisy_policy_moments(policy, mu, Sigma, problem.obs_var)  # u moments, C = cov(x_tr, u)
    # joint of the GP input (x, u) and its covariance with the whole augmented state
    cov_tr_in = jnp.concatenate([Sigma[:, :n], Cu], axis=1)             # cov(x_tr, (x, u))   [q, D]
    m_in = jnp.concatenate([mu[:n], Mu])
    s_in = jnp.concatenate([cov_tr_in[:n], jnp.concatenate([Cu[:n].T, Su], axis=1)], axis=0)
    P = problem.P                                                       # GP input z = P (x, u)
    M_d, S_d, V_z = gp_moments(problem.factors, P @ m_in, P @ s_in @ P.T, problem.weights)
    if problem.delta_scale is not None:                                 # Delta -> diag(d) Delta
        d = problem.delta_scale
        M_d, S_d, V_z = d * M_d, d[:, None] * S_d * d[None, :], V_z * d[None, :]
    V = P.T @ V_z                                                       # inv(s_in) cov((x,u), Delta)
    cov_d_tr = conditional_cross_cov(V, cov_tr_in.T)                    # cov(Delta, x_tr)    [n, q]
    # x' = x + Delta + w
    mean_x = mu[:n] + M_d
    cov_x = Sigma[:n, :n] + S_d + cov_d_tr[:, :n] + cov_d_tr[:, :n].T + jnp.diag(problem.factors.noise_var)
    # x_r' = A_r x_r + B_r n (the reference's Kalman predict), and cov(x', x_r') by conditional independence
    A_r = problem.A_r
    mean_r, cov_r, _ = linear_predict(mu[n:], Sigma[n:, n:], A_r, problem.B_r)
    cov_x_r = (Sigma[:n, n:] + cov_d_tr[:, n:]) @ A_r.T                 # cov(x', x_r')
    mean, cov = joint(mean_x, cov_x, mean_r, cov_r, cov_x_r)
    return Belief(mean, symmetrize(cov))


def _rollout(policy: Policy, cost: StageCost, belief0: Belief, problem: Problem,
             H: int) -> tuple[jax.Array, Belief]:
    """Expected stage costs [H] and the beliefs [H] after each step; with ``problem.input_weight`` each stage
    cost ``k`` also holds ``rho E[u_{k-1}^T u_{k-1}]``."""
    if problem.weights is None:                                         # data only: once, not per step
        problem = problem._replace(weights=pair_weights(problem.factors))

    def body(belief: Belief, _: None) -> tuple[Belief, tuple[jax.Array, Belief]]:
        nxt = propagate_step(policy, belief, problem)
        stage = cost.jax_expected(nxt.mean, nxt.cov)
        if problem.input_weight is not None:  # the step's policy moments again: small next to the GP's
            M_u, S_u, _ = noisy_policy_moments(policy, belief.mean, belief.cov, problem.obs_var)
            stage = stage + problem.input_weight * (M_u @ M_u + jnp.trace(S_u))
        return nxt, (stage, nxt)

    _, (costs, beliefs) = jax.lax.scan(body, belief0, None, length=H)
    return costs, beliefs


def _total(policy: Policy, cost: StageCost, belief0: Belief, problem: Problem, H: int) -> jax.Array:
    """``V``; a batch of start beliefs is an equally weighted mixture: the mean of the components' ``V``, each
    with its own preview noise when ``problem.B_r`` is a batch [B, q_r, p] too."""
    if belief0.mean.ndim == 2:
        B_r_axis = 0 if problem.B_r.ndim == 3 else None
        costs = jax.vmap(lambda b, B_r: _rollout(policy, cost, b, problem._replace(B_r=B_r), H)[0],
                         in_axes=(0, B_r_axis))(belief0, problem.B_r)
        return jnp.sum(costs) / belief0.mean.shape[0]
    return jnp.sum(_rollout(policy, cost, belief0, problem, H)[0])


_value = jax.jit(_total, static_argnums=4)
_value_and_grad = jax.jit(jax.value_and_grad(_total), static_argnums=4)
_trajectory = jax.jit(_rollout, static_argnums=4)


def _problem(model: Any, reference: LinearReference | Sequence[LinearReference], Hr: int,
             obs_noise_var: object = None, input_weight: object = 0.0, delta_scale: object = None) -> Problem:
    """The propagation's data: the GP's factors and pair weights (the model's float64 JAX arrays) and the
    rest as float64 numpy arrays, which the jitted functions take as float64 (a JAX array made here, outside
    the float64 scope of the call, would be float32). A sequence of references (one per start belief, the
    same filter up to its noise, as :func:`_check` makes sure) gives ``B_r`` [B, q_r, p]."""
    gp: GPModel = getattr(model, "gp", model)
    P = model.input_map if hasattr(model, "input_map") else np.eye(gp.D)
    if isinstance(reference, LinearReference):
        A_r, B_r, _ = reference.augment(Hr)
    else:
        A_r, B_r = reference[0].augment(Hr).A_r, np.stack([ref.augment(Hr).B_r for ref in reference])
    obs_var = None if obs_noise_var is None else \
        np.concatenate([as_nonnegative("obs_noise_var", obs_noise_var, gp.E), np.zeros(A_r.shape[0])])
    rho = nonnegative_float("input_weight", input_weight)
    weight = None if rho == 0 else np.float64(rho)  # 0: the structure (and program) without the input term
    scale = None if delta_scale is None else as_nonnegative("delta_scale", delta_scale, gp.E)
    return Problem(gp.factors, np.asarray(P, dtype=float), np.asarray(A_r, dtype=float),
                   np.asarray(B_r, dtype=float), obs_var, weight, scale, gp.pair_weights)


def _check(policy: Policy, model: Any, reference: LinearReference | Sequence[LinearReference], cost: StageCost,
           mean0: object, cov0: object, H: int) -> tuple[int, int, np.ndarray, np.ndarray, int]:
    if not isinstance(policy, POLICY_TYPES):
        raise TypeError(f"policy must be one of {[cls.__name__ for cls in POLICY_TYPES]}, got "
                        f"{type(policy).__name__}")
    if not all(hasattr(cost, a) for a in ("jax_expected", "dim")):
        raise TypeError("cost must be a stage cost on the augmented state with an analytic expectation "
                        f"(SaturatingCost, TipTrackingCost, ...), got {type(cost).__name__}")
    if jax.tree_util.tree_leaves(cost) == [cost]:
        raise TypeError(f"cost {type(cost).__name__} is not a JAX pytree: register its class with "
                        "jax.tree_util.register_pytree_node_class (its weights as the leaves)")
    gp: GPModel = getattr(model, "gp", model)
    if not isinstance(gp, GPModel):
        raise TypeError(f"model must be a DynamicsModel or GPModel, got {type(model).__name__}")
    n = gp.E
    n_in = len(getattr(model, "state_inputs", range(n)))
    if gp.D != n_in + policy.m:
        raise ValueError(f"the GP maps {gp.D} inputs to {gp.E} outputs, but the policy has m = {policy.m}: "
                         f"expected D = n + m = {n_in + policy.m} (n = {n_in} states seen by the GP)")
    mean0, cov0 = np.asarray(mean0, dtype=float), np.asarray(cov0, dtype=float)
    if not isinstance(reference, LinearReference):  # one reference per start belief
        refs = list(reference) if isinstance(reference, Sequence) else []
        if not refs or not all(isinstance(ref, LinearReference) for ref in refs):
            raise TypeError(f"reference must be a LinearReference or a sequence of them, got {reference!r}")
        if mean0.ndim != 2 or len(refs) != mean0.shape[0]:
            raise ValueError(f"a sequence of {len(refs)} references needs as many start beliefs, mean0 [B, q]; "
                             f"got mean0 of shape {list(mean0.shape)}")
        reference = refs[0]
        if not all(np.array_equal(ref.A_f, reference.A_f) and np.array_equal(ref.S, reference.S) for ref in refs):
            raise ValueError("the references of a batch of start beliefs may differ only in their noise B_f: "
                             "their A_f and S must be the same")
    if reference.n != n:
        raise ValueError(f"reference.S maps to {reference.n} states, the model has n = {n}")
    q = policy.q
    if (q - n) % reference.p or q <= n:
        raise ValueError(f"policy.q = {q} is not n + p*Hr for n = {n}, p = {reference.p}")
    Hr = (q - n) // reference.p
    if cost.dim != q:
        raise ValueError(f"cost acts on {cost.dim} variables, the augmented state has q = {q}")
    if mean0.ndim == 2:  # a batch of start beliefs
        if cov0.ndim != 3 or cov0.shape[0] != mean0.shape[0]:
            raise ValueError(f"with a batch of start means [B, q] = {list(mean0.shape)}, cov0 must be [B, q, q], "
                             f"got {list(cov0.shape)}")
        mean0 = np.stack([as_vector(f"mean0[{b}]", mu, q) for b, mu in enumerate(mean0)])
        cov0 = np.stack([as_psd(f"cov0[{b}]", c, q) for b, c in enumerate(cov0)])
    else:
        mean0, cov0 = as_vector("mean0", mean0, q), as_psd("cov0", cov0, q)
    return n, Hr, mean0, cov0, positive_int("H", H)


def long_term_cost(policy: Policy, model: Any, reference: LinearReference | Sequence[LinearReference],
                   cost: StageCost, mean0: object, cov0: object, H: int, grad: bool = False, *,
                   obs_noise_var: object = None, input_weight: float = 0.0,
                   delta_scale: object = None) -> float | tuple[float, np.ndarray]:
    r"""Expected H-step cost :math:`V = \sum_{k=1}^H E[c(x^{tr}_k)] + \rho \sum_{k=0}^{H-1} E[u_k^\top u_k]` of a
    policy under the GP model.

    Parameters
    ----------
    policy : Policy
        Any of the policies of :mod:`gptrack_ctrl.policies`, on the augmented state of dimension ``q = n + p*Hr``.
    model : DynamicsModel or GPModel
        GP dynamics model of ``x_{k+1} - x_k`` given ``(x_k, u_k)``.
    reference : LinearReference or sequence of LinearReference
        The preview model; with a batch of ``B`` start beliefs, optionally one reference per component, of the
        same filter ``A_f`` and ``S`` and each with its own noise ``B_f`` (a mixture of reference speeds).
    cost : StageCost
        Stage cost on the augmented state with an analytic expectation, a JAX pytree, e.g.
        :func:`gptrack_ctrl.costs.tracking_cost` (the paper's) or :class:`~gptrack_ctrl.costs.TipTrackingCost`.
    mean0 : array_like [q] or [B, q]
    cov0 : array_like [q, q] or [B, q, q]
        Initial belief over ``x_tr``; a batch of ``B`` beliefs is an equally weighted Gaussian mixture, and
        ``V`` is then the mean of the ``B`` components' costs (each propagated on its own).
    H : int
        Prediction horizon in steps.
    grad : bool
        Also return the exact gradient with respect to ``policy.params``.
    obs_noise_var : float or array_like [n], optional
        Variance of the noise on the plant state that the policy sees, ``u = pi(x + v, x_r)``,
        ``v ~ N(0, diag(obs_noise_var))`` (e.g. ``model.noise_var``); ``None`` (default): the true state.
    input_weight : float
        ``rho >= 0``, the weight of the expected input energy ``E[u^T u]`` per step (of the input that the
        policy computes, before the plant). 0 (default): the state cost alone.
    delta_scale : array_like [n], optional
        A perturbed model: the GP's predicted increment ``x_{k+1} - x_k`` scaled per state, ``Delta -> d * Delta``
        (the process noise unchanged); ``None`` (default): the model as it is.

    Returns
    -------
    float, or (float, ndarray [len(policy.params)])
    """
    _, Hr, mean0, cov0, H = _check(policy, model, reference, cost, mean0, cov0, H)
    problem = _problem(model, reference, Hr, obs_noise_var, input_weight, delta_scale)
    with float64():
        args = (policy, cost, Belief(jnp.asarray(mean0), jnp.asarray(cov0)), problem, H)
        if grad:
            value, g_policy = _value_and_grad(*args)
            value, g = float(value), np.asarray(ravel_pytree(g_policy)[0], dtype=float)
        else:
            value = float(_value(*args))
    if not np.isfinite(value) or (grad and not np.all(np.isfinite(g))):
        raise FloatingPointError("long_term_cost: the propagation produced NaN/inf (GP model or policy "
                                 "out of range)")
    return (value, g) if grad else value


def predict_trajectory(policy: Policy, model: Any, reference: LinearReference, cost: StageCost,
                       mean0: object, cov0: object, H: int, *, obs_noise_var: object = None,
                       input_weight: float = 0.0,
                       delta_scale: object = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted beliefs and expected stage costs of the H-step propagation (arguments as for
    :func:`long_term_cost`).

    Returns
    -------
    means : ndarray [H, q]
    covs : ndarray [H, q, q]
    costs : ndarray [H]
        ``E[c(x_tr_k)]``, ``k = 1 .. H`` (plus ``input_weight * E[u_{k-1}^T u_{k-1}]``).
    """
    _, Hr, mean0, cov0, H = _check(policy, model, reference, cost, mean0, cov0, H)
    if mean0.ndim != 1:
        raise ValueError("predict_trajectory takes one start belief, mean0 [q] and cov0 [q, q]")
    problem = _problem(model, reference, Hr, obs_noise_var, input_weight, delta_scale)
    with float64():
        costs, beliefs = _trajectory(policy, cost, Belief(jnp.asarray(mean0), jnp.asarray(cov0)), problem, H)
        return np.asarray(beliefs.mean), np.asarray(beliefs.cov), np.asarray(costs)


_step = jax.jit(propagate_step)


def one_step(policy: Policy, model: Any, reference: LinearReference, mean: object,
             cov: object, *, obs_noise_var: object = None, delta_scale: object = None) -> tuple[np.ndarray, np.ndarray]:
    """One propagation step ``p(x_tr) -> p(x_tr')`` as numpy arrays (for inspection and tests;
    ``obs_noise_var`` and ``delta_scale`` as for :func:`long_term_cost`).

    Returns
    -------
    mean_next : ndarray [q]
    cov_next : ndarray [q, q]
    """
    q = policy.q
    _, Hr, mean, cov, _ = _check(policy, model, reference, SaturatingCost(np.zeros((q, q))), mean, cov, 1)
    problem = _problem(model, reference, Hr, obs_noise_var, delta_scale=delta_scale)
    with float64():
        nxt = _step(policy, Belief(jnp.asarray(mean), jnp.asarray(cov)), problem)
        return np.asarray(nxt.mean), np.asarray(nxt.cov)
