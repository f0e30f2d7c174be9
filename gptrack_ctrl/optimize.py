"""Policy improvement: L-BFGS-B on the analytic expected H-step cost and its exact gradient, with restarts."""

from __future__ import annotations

import inspect
import os
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
from tqdm.auto import tqdm

from ._checks import as_array, check_rng, nonnegative_float, positive_int
from ._numpy_api import float64
from .costs import StageCost
from .policies import Policy
from .propagate import long_term_cost
from .reference import LinearReference


class PolicyOptimizationWarning(RuntimeWarning):
    """The optimiser failed or hit non-finite values; the best policy seen so far is kept."""


@dataclass
class OptimizationResult:
    """Outcome of :func:`optimize_policy`.

    Attributes
    ----------
    policy : Policy
        Best policy found (the initial one if nothing improved on it).
    value : float
        Its expected H-step cost (robust cost with ``perturbations``).
    initial_value : float
        Expected cost (robust cost with ``perturbations``) of the initial policy.
    runs : list of dict
        Per run: ``start`` (0 for the given start, then the restarts), final ``value``, iterations ``nit``,
        evaluations ``nfev``, ``message`` (L-BFGS-B's, or why ``stall`` or ``give_up`` ended it) and
        ``success`` (L-BFGS-B's, true as well for a run ended by ``stall`` or ``give_up``).
    seconds : float
        Wall time.
    """

    policy: Policy
    value: float
    initial_value: float
    runs: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0


def ensemble_costs(policy: Policy, model: Any,
                   reference: LinearReference | Sequence[LinearReference], cost: StageCost, mean0: object,
                   cov0: object, H: int, delta_scales: object = None, *, grad: bool = False,
                   **options: Any) -> list[Any]:
    """:func:`~gptrack_ctrl.propagate.long_term_cost` on each model of an ensemble, in row order.

    ``delta_scales`` [S, n] are the increment scales of the models (``None``: the GP alone); ``grad`` and
    ``options`` (``obs_noise_var``, ``input_weight``) as for ``long_term_cost``. Returns one value, or one
    ``(value, gradient)`` pair, per model.
    """
    rows = [None] if delta_scales is None else list(delta_scales)
    return [long_term_cost(policy, model, reference, cost, mean0, cov0, H, grad=grad, delta_scale=d, **options)
            for d in rows]


def search_objective(policy: Policy, model: Any, reference: LinearReference | Sequence[LinearReference],
                     cost: StageCost, mean0: object, cov0: object, H: int, *, perturbations: object = None,
                     obs_noise_var: object = None, input_weight: float = 0.0, delta_scales: object = None
                     ) -> Callable[[np.ndarray, bool], Any]:
    """The objective :func:`optimize_policy` minimises, as ``objective(theta, grad)``: the expected H-step cost
    of ``policy.with_params(theta)`` (a float), or with ``grad`` its ``(value, gradient)``; the arguments as for
    :func:`optimize_policy`.

    Raises
    ------
    ValueError
        If ``perturbations`` is not finite [P, n_params] or ``delta_scales`` not finite and non-negative [S, n].
    """
    size = policy.params.size
    scales = np.ones((1, size))  # theta_i = theta * scales[i]; row 0 is the nominal
    if perturbations is not None:
        eps = np.asarray(perturbations, dtype=float)
        if eps.ndim != 2 or eps.shape[1] != size or not np.all(np.isfinite(eps)):
            raise ValueError(f"perturbations must be finite [P, {size}], got shape {list(eps.shape)}")
        scales = np.vstack([scales, 1.0 + eps])
    if delta_scales is not None:
        d = np.asarray(delta_scales, dtype=float)
        if d.ndim != 2 or not d.shape[0] or not np.all(np.isfinite(d)) or np.any(d < 0):
            raise ValueError(f"delta_scales must be finite, non-negative [S, n], got {delta_scales!r}")
        delta_scales = d

    def objective(theta: np.ndarray, grad: bool) -> float | tuple[float, np.ndarray]:
        """Mean of the expected costs (and gradients) over the nominal and perturbed parameters and over the
        models of the ensemble."""
        values, grads = [], []
        for scale in scales:
            for out in ensemble_costs(policy.with_params(theta * scale), model, reference, cost, mean0, cov0, H,
                                      delta_scales, grad=grad, obs_noise_var=obs_noise_var,
                                      input_weight=input_weight):
                values.append(out[0] if grad else out)
                if grad:
                    grads.append(scale * out[1])  # d/dtheta V(theta * scale) = scale * V'(theta * scale)
        value = float(np.mean(values))
        return (value, np.mean(grads, axis=0)) if grad else value

    return objective


#: the keyword arguments of :func:`optimize_policy` that shape its objective: those of :func:`search_objective`
_OBJECTIVE_KEYWORDS = frozenset(name for name, parameter in inspect.signature(search_objective).parameters.items()
                                if parameter.kind is parameter.KEYWORD_ONLY)


def stop_rule(name: str, rule: object, check: Callable[[str, object], float]) -> tuple[int, float]:
    """``(evaluations, number)`` of a ``stall`` or ``give_up`` rule, ``(0, 0.0)`` for ``None``."""
    if rule is None:
        return 0, 0.0
    if not isinstance(rule, Sequence) or isinstance(rule, str) or len(rule) != 2:
        raise ValueError(f"{name} must be None or a pair (evaluations, number), got {rule!r}")
    return positive_int(f"{name}[0]", rule[0]), check(f"{name}[1]", rule[1])


def optimize_policy(policy: Policy, model: Any,
                    reference: LinearReference | Sequence[LinearReference], cost: StageCost,
                    mean0: object, cov0: object, H: int, *, maxiter: int = 150, restarts: int = 1,
                    restart_scale: float = 0.3, rng: np.random.Generator | None = None,
                    perturbations: object = None, obs_noise_var: object = None, input_weight: float = 0.0,
                    delta_scales: object = None, stall: tuple[int, float] | None = None,
                    give_up: tuple[int, float] | None = None, progress: bool | str = False) -> OptimizationResult:
    """Minimise :func:`~gptrack_ctrl.propagate.long_term_cost` over the policy parameters.

    With ``perturbations`` ``eps`` [P, n_params] the objective is the perturbation-robust cost
    ``(V(theta) + sum_i V(theta * (1 + eps_i))) / (P + 1)``: the nominal and ``P`` fixed multiplicative
    perturbations of the parameters (common random numbers, so the objective stays deterministic), with the
    gradient by the chain rule. A policy on the edge of a cliff of the expected cost then scores the cliff.
    With ``delta_scales`` ``d`` [S, n] it is the mean over an ensemble of ``S`` models, the GP's predicted
    increment scaled per state by each row (``long_term_cost(..., delta_scale=d_s)``; a row of ones is the GP
    itself): a policy must then work on every model, not only on the one whose errors it can exploit.

    The first run starts from ``policy``; each restart starts from the best parameters so far perturbed by
    ``restart_scale * (|theta| + 0.1) * N(0, 1)`` (``rng`` required when ``restarts > 0``). The lowest cost
    over all runs wins. A run that fails (non-finite values, optimiser error) is reported with a
    :class:`PolicyOptimizationWarning`, never returned as a result.

    A run ends at ``maxiter`` iterations or at L-BFGS-B's own convergence test, and earlier with ``stall`` or
    ``give_up``; both count the run's evaluations and are checked after each iteration, so the result stays
    deterministic. ``stall=(w, tol)``: the run ends once its best value improved by less than
    ``tol * |best|`` over its last ``w`` evaluations (a search that has found its minimum to within
    ``tol`` and only creeps along a flat valley). ``give_up=(k, bar)``: the run ends after ``k`` evaluations if
    its best value is still above ``bar`` (a second start that has not even reached the first start's cost).

    Parameters
    ----------
    policy : Policy
        Initial policy (warm start).
    model, reference, cost, mean0, cov0, H
        As for :func:`~gptrack_ctrl.propagate.long_term_cost`.
    maxiter : int
        L-BFGS-B iterations per run.
    restarts : int
        Extra runs from perturbed starts.
    restart_scale : float
        Relative size of the restart perturbation.
    rng : numpy.random.Generator, optional
        Needed when ``restarts > 0``.
    perturbations : array_like [P, n_params], optional
        Relative parameter perturbations of the robust objective; ``None`` (default): the nominal cost only.
        ``value`` and ``initial_value`` of the result are then robust costs.
    obs_noise_var : float or array_like [n], optional
        Noise variance on the state the policy sees (see :func:`~gptrack_ctrl.propagate.long_term_cost`).
    input_weight : float
        Weight of the expected input energy per step (see :func:`~gptrack_ctrl.propagate.long_term_cost`);
        ``value`` and ``initial_value`` then include it.
    delta_scales : array_like [S, n], optional
        Increment scales of the model ensemble; ``None`` (default): the GP alone. ``value`` and
        ``initial_value`` are then ensemble means.
    stall : (int, float), optional
        ``(evaluations, relative tolerance)`` of the stall test above; ``None`` (default): none.
    give_up : (int, float), optional
        ``(evaluations, value)`` of the give-up test above; ``None`` (default): none.
    progress : bool or str
        Show a progress bar over function evaluations; a string is its label (default "policy search").

    Returns
    -------
    OptimizationResult

    Raises
    ------
    ValueError
        If the cost has no finite ``upper_bound`` (a failed evaluation is scored above any reachable value), or
        ``stall`` or ``give_up`` is malformed.
    """
    maxiter = positive_int("maxiter", maxiter)
    stall_w, stall_tol = stop_rule("stall", stall, nonnegative_float)
    give_up_k, give_up_bar = stop_rule("give_up", give_up, lambda name, v: float(as_array(name, v, ())))
    restarts = positive_int("restarts", restarts, minimum=0)
    if restarts and rng is None:
        raise ValueError("rng (a numpy.random.Generator) is required when restarts > 0")
    if rng is not None:
        check_rng("rng", rng)
    bound = getattr(cost, "upper_bound", None)
    if bound is None or not np.isfinite(bound):
        raise ValueError(f"the policy search needs a bounded stage cost (upper_bound), got {cost!r} with "
                         f"upper_bound = {bound}: use a saturating cost such as costs.tracking_cost")
    t0 = time.perf_counter()
    theta0 = policy.params
    objective = search_objective(policy, model, reference, cost, mean0, cov0, H, perturbations=perturbations,
                                 obs_noise_var=obs_noise_var, input_weight=input_weight, delta_scales=delta_scales)
    initial = objective(theta0, False)
    best_theta, best_value = theta0.copy(), initial
    bar = tqdm(desc=progress if isinstance(progress, str) else "policy search", unit="eval", disable=not progress,
               leave=False)
    u_max = np.asarray(policy.u_max, dtype=float)
    # above any finite value: V <= H (upper_bound + rho |u_max|^2), every policy here being bounded by u_max
    fail_value = float(H) * (bound + nonnegative_float("input_weight", input_weight) * float(u_max @ u_max)) + 1.0

    run_best: list[float] = []  # the current run's best value after each of its evaluations
    stopped: list[str] = []

    def fun(theta: np.ndarray) -> tuple[float, np.ndarray]:
        nonlocal best_theta, best_value
        bar.update()
        try:
            value, grad = objective(theta, True)
        except FloatingPointError:
            value, grad = fail_value, np.zeros_like(theta)
        if value < best_value:
            best_theta, best_value = theta.copy(), value
        run_best.append(min(value, run_best[-1]) if run_best else value)
        bar.set_postfix(best=f"{best_value:.4f}")
        return value, grad

    def check_stop(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        n, best = len(run_best), run_best[-1]
        if give_up_k and n >= give_up_k and best > give_up_bar:
            stopped.append(f"gave up: best {best:.6g} above {give_up_bar:.6g} after {n} evaluations")
        elif stall_w and n > stall_w and run_best[-1 - stall_w] - best < stall_tol * abs(best):
            stopped.append(f"stalled: less than {stall_tol:g} relative over the last {stall_w} evaluations")
        if stopped:
            raise StopIteration

    runs = []
    for run in range(restarts + 1):
        start = theta0 if run == 0 else best_theta + restart_scale * (np.abs(best_theta) + 0.1) * \
            rng.standard_normal(theta0.shape)
        run_best.clear()
        stopped.clear()
        try:
            res = scipy.optimize.minimize(fun, start, jac=True, method="L-BFGS-B", options={"maxiter": maxiter},
                                          callback=check_stop if stall_w or give_up_k else None)
            runs.append({"start": run, "value": float(res.fun), "nit": int(res.nit), "nfev": int(res.nfev),
                         "message": stopped[0] if stopped else str(res.message),
                         "success": bool(res.success or stopped)})
            if not np.isfinite(res.fun) or res.fun >= fail_value:
                warnings.warn(f"policy search run {run} ended in a non-finite region: {res.message}",
                              PolicyOptimizationWarning, stacklevel=2)
        except (ValueError, np.linalg.LinAlgError) as exc:
            runs.append({"start": run, "value": float("nan"), "nit": 0, "nfev": len(run_best), "message": repr(exc),
                         "success": False})
            warnings.warn(f"policy search run {run} failed: {exc!r}; keeping the best policy so far",
                          PolicyOptimizationWarning, stacklevel=2)
    bar.close()
    return OptimizationResult(policy.with_params(best_theta), float(best_value), float(initial), runs,
                              time.perf_counter() - t0)


def available_cpus() -> int:
    """CPUs this process may run on (its affinity where the OS reports one, else ``os.cpu_count()``)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def optimize_from_starts(starts: list[Policy], model: Any,
                         reference: LinearReference | Sequence[LinearReference], cost: StageCost,
                         mean0: object, cov0: object, H: int, *, workers: int | None = None,
                         rng: np.random.Generator | None = None, give_up_after: int | None = None,
                         progress: bool = False, **options: Any) -> list[OptimizationResult | FloatingPointError]:
    """:func:`optimize_policy` from each of several starts, the searches run concurrently in threads.

    One evaluation of the expected cost keeps about one core busy, and the compiled JAX programs release the
    interpreter while they run, so on a machine with two or more cores two searches take about the time of one.
    Each search is deterministic given its start: with ``restarts`` each gets its own child of ``rng``
    (``rng.spawn``), so the result does not depend on ``workers`` or on the order in which threads run.

    Parameters
    ----------
    starts : list of Policy
        Initial policies, one search each.
    model, reference, cost, mean0, cov0, H
        As for :func:`optimize_policy`.
    workers : int, optional
        Threads; ``None`` (default): one per start, at most :func:`available_cpus`. ``1`` runs the searches
        one after the other in this thread.
    rng : numpy.random.Generator, optional
        Parent of the searches' generators (needed with ``restarts > 0``); its stream is not advanced (spawning
        only counts its children).
    give_up_after : int, optional
        Every search but the first ends after this many evaluations if its best value is still above the
        objective at the first start (``optimize_policy(give_up=(give_up_after, V(starts[0])))``): it can then
        hardly end below the first search, which starts there. ``None`` (default): every search runs its course.
    progress : bool
        A progress bar per search, labelled with its start's number.
    **options
        The other keyword arguments of :func:`optimize_policy` (``maxiter``, ``restarts``, ``perturbations``,
        ...), the same for every search.

    Returns
    -------
    list
        Per start, in order: its :class:`OptimizationResult`, or the :class:`FloatingPointError` that stopped
        it (a start whose expected cost cannot be evaluated), for the caller to report.
    """
    if not starts:
        return []
    workers = min(len(starts), available_cpus()) if workers is None else positive_int("workers", workers)
    rngs = [None] * len(starts) if rng is None else check_rng("rng", rng).spawn(len(starts))
    if "give_up" in options:
        raise TypeError("optimize_from_starts sets give_up per search: pass give_up_after instead")
    give_up = [None] * len(starts)
    if give_up_after is not None and len(starts) > 1:
        give_up_after = positive_int("give_up_after", give_up_after)
        objective_options = {k: v for k, v in options.items() if k in _OBJECTIVE_KEYWORDS}
        try:
            bar = search_objective(starts[0], model, reference, cost, mean0, cov0, H,
                                   **objective_options)(starts[0].params, False)
        except FloatingPointError:
            bar = np.inf  # the first start cannot be scored: nothing to compare with
        if np.isfinite(bar):
            give_up[1:] = [(give_up_after, bar)] * (len(starts) - 1)

    def search(i: int) -> OptimizationResult | FloatingPointError:
        label = f"policy search {i + 1}/{len(starts)}" if progress and len(starts) > 1 else progress
        try:
            return optimize_policy(starts[i], model, reference, cost, mean0, cov0, H, rng=rngs[i], progress=label,
                                   give_up=give_up[i], **options)
        except FloatingPointError as exc:
            return exc

    if workers == 1:
        return [search(i) for i in range(len(starts))]
    # BLAS thread limits are process-wide: hold one for the whole block, so that the threads' own scopes
    # neither overlap with the caller's setting nor restore it while another search still runs
    with float64(), ThreadPoolExecutor(max_workers=workers, thread_name_prefix="policy-search") as pool:
        return list(pool.map(search, range(len(starts))))
