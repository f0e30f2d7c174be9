r"""The exact multi-output GP as a numpy-facing model: construction, training, prediction, persistence.

Its calls scope float64 and one BLAS thread (:func:`gptrack_ctrl._numpy_api.float64`) around the pure JAX
functions of :mod:`~gptrack_ctrl.gp.kernel`, :mod:`~gptrack_ctrl.gp.moments` and
:mod:`~gptrack_ctrl.gp.training`.
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import _io
from .._checks import as_array, as_psd, check_rng, positive_int
from .._numpy_api import float64
from .factors import (
    DEFAULT_BUCKET,
    JITTERS,
    GPFactors,
    GPJitterWarning,
    _compute_factors_jit,
    padded_size,
)
from .kernel import _predict_jit
from .moments import _moments_jit, _pair_weights_jit
from .sparse import compute_sparse_factors, fitc_nlml_per_output
from .training import (
    GPOptimizationWarning,
    LogHyperparameters,
    _check_data,
    _input_scale,
    _minimize,
    _nlml_jit,
    _pad_data,
    _target_scale,
)
from .training import optimize_inducing as _optimize_inducing_joint


def _hyper_array(name: str, value: object, E: int, D: int | None) -> np.ndarray:
    """Broadcast a scalar / [D] / [E] / [E, D] hyperparameter and require it finite and positive."""
    arr = np.asarray(value, dtype=float) if not isinstance(value, np.ndarray) else value.astype(float)
    target = (E,) if D is None else (E, D)
    pretty = "[E]" if D is None else "[E, D] (or [D] shared by all outputs)"
    try:
        arr = np.broadcast_to(arr, target).copy()
    except ValueError:
        raise ValueError(f"{name} must have shape {pretty} = {list(target)}, got {list(np.shape(value))}") \
            from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    if np.any(arr <= 0):
        raise ValueError(f"{name} must be positive, got {arr.tolist()}")
    return arr


class GPModel:
    """E independent SE-ARD GPs on shared inputs, factored at construction.

    Parameters
    ----------
    X : array_like [N, D]
        Training inputs.
    Y : array_like [N, E] (or [N] for one output)
        Training targets.
    lengthscales : array_like [E, D] (or [D] shared, or scalar)
        ARD length-scales ``ell`` (positive).
    signal_std : array_like [E] (or scalar)
        Signal standard deviations ``alpha`` (positive).
    noise_std : array_like [E] (or scalar)
        Observation-noise standard deviations ``sn`` (positive).
    bucket : int, default 50
        The stored factors are padded to a multiple of ``bucket`` points with zero-weight points.
    inducing : array_like [M, D], optional
        Inducing inputs ``Z``, held fixed: the model is then the FITC sparse GP
        (:mod:`~gptrack_ctrl.gp.sparse`), whose ``predict``/``predict_moments`` keep this contract at a cost
        in ``M`` instead of ``N``; its factors hold ``Z`` in place of ``X``. ``None`` (default): the exact GP.

    Attributes
    ----------
    X, Y : ndarray
        The training data (unpadded).
    N, D, E : int
        Number of points, inputs and outputs.
    lengthscales : ndarray [E, D]
    signal_std, noise_std : ndarray [E]
    factors : GPFactors
        Padded factors (jnp float64 arrays) for :func:`moments` and :func:`predict_latent`.
    pair_weights : jax.Array [E(E+1)/2, N, N]
        :func:`pair_weights` of the factors, formed on first use and kept.
    inducing : ndarray [M, D] or None
        The FITC inducing inputs.
    log_marginal_likelihood : float
        Sum over outputs of the log marginal likelihood (no penalty; FITC's for a sparse model).
    log_marginal_likelihood_per_output : ndarray [E]
    jitter : ndarray [E]
        Relative jitter that was needed per output (0 normally).

    Raises
    ------
    ValueError
        Wrong shapes, NaN/inf, non-positive hyperparameters, fewer points than inputs.
    numpy.linalg.LinAlgError
        If a kernel matrix cannot be factorised even with the largest jitter.
    """

    def __init__(self, X: object, Y: object, lengthscales: object, signal_std: object, noise_std: object,
                 *, bucket: int = DEFAULT_BUCKET, inducing: object = None) -> None:
        X, Y = _check_data(X, Y)
        self.X, self.Y = X, Y
        self.N, self.D = X.shape
        self.E = Y.shape[1]
        self.bucket = positive_int("bucket", bucket)
        self.lengthscales = _hyper_array("lengthscales", lengthscales, self.E, self.D)
        self.signal_std = _hyper_array("signal_std", signal_std, self.E, None)
        self.noise_std = _hyper_array("noise_std", noise_std, self.E, None)
        self.inducing = None if inducing is None else as_array("inducing", inducing, (None, self.D)).copy()
        self._pair_weights: jax.Array | None = None
        if self.inducing is not None and len(self.inducing) < 1:
            raise ValueError("inducing must hold at least one input [M, D]")
        if self.inducing is None:
            self._factorize()
        else:
            self._factorize_sparse()

    # ------------------------------------------------------------------ construction helpers
    def _factorize(self) -> None:
        n_pad = padded_size(self.N, self.bucket)
        Xp, Yp, mask = _pad_data(self.X, self.Y, n_pad)
        sf2, sn2 = self.signal_std**2, self.noise_std**2
        jitter = np.zeros(self.E)
        with float64():
            args = [jnp.asarray(a) for a in (Xp, Yp, mask, self.lengthscales, sf2, sn2)]
            for level in JITTERS:
                factors, ok = _compute_factors_jit(*args, jnp.asarray(jitter))
                ok = np.asarray(ok)
                if ok.all():
                    break
                bad = ~ok
                nxt = [j for j in JITTERS if j > level]
                if not nxt:
                    raise np.linalg.LinAlgError(
                        f"kernel matrix of output(s) {np.flatnonzero(bad).tolist()} is not positive "
                        f"definite even with jitter {level:g} * signal variance; check the data for "
                        f"duplicated inputs with conflicting targets and the hyperparameters")
                jitter[bad] = nxt[0]
            if np.any(jitter > 0):
                warnings.warn(f"kernel matrix needed jitter {jitter.tolist()} (relative to the signal "
                              f"variance) per output to be positive definite", GPJitterWarning, stacklevel=3)
            self.factors: GPFactors = factors
            self.jitter = jitter
            hyp = LogHyperparameters(*(jnp.asarray(np.log(h)) for h in (self.lengthscales, self.signal_std,
                                                                          self.noise_std)))
            nlml = np.asarray(_nlml_jit(hyp, args[0], args[1], args[2],
                                        jnp.asarray(jitter)))
        self.log_marginal_likelihood_per_output = -nlml
        self.log_marginal_likelihood = float(-nlml.sum())

    def _factorize_sparse(self) -> None:
        Xp, Yp, mask = _pad_data(self.X, self.Y, padded_size(self.N, self.bucket))
        with float64():
            data = [jnp.asarray(a) for a in (Xp, Yp, mask, self.inducing)]
            hyp = [jnp.asarray(a) for a in (self.lengthscales, self.signal_std**2, self.noise_std**2)]
            factors, ok = compute_sparse_factors(*data, *hyp)
            if not np.all(np.asarray(ok)):
                raise np.linalg.LinAlgError(
                    f"the FITC factorisation of output(s) {np.flatnonzero(~np.asarray(ok)).tolist()} failed; "
                    "check for duplicated inducing inputs")
            nlml = fitc_nlml_per_output(*data, *hyp)
        self.factors = factors
        self.jitter = np.zeros(self.E)
        self.log_marginal_likelihood_per_output = -nlml
        self.log_marginal_likelihood = float(-nlml.sum())

    def __getstate__(self) -> dict[str, Any]:
        """Pickled with the factors as numpy arrays and without the pair weights (formed again on first use):
        JAX arrays unpickled where float64 is off would come back as float32."""
        state = dict(self.__dict__)
        state["factors"] = jax.tree_util.tree_map(np.asarray, self.factors)
        state["_pair_weights"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        with float64():
            self.factors = jax.tree_util.tree_map(jnp.asarray, state["factors"])

    @property
    def pair_weights(self) -> jax.Array:
        """The data-only weights ``beta_a beta_b^T - delta_ab iK_a`` of the moment matching's N x N
        contractions (:func:`~gptrack_ctrl.gp.pair_weights`), formed on first use and kept: every belief
        propagation on this model takes them as data instead of forming them per call."""
        if self._pair_weights is None:
            with float64():
                self._pair_weights = _pair_weights_jit(self.factors)
        return self._pair_weights

    @property
    def noise_var(self) -> np.ndarray:
        """Observation-noise variances ``sn^2`` [E]."""
        return self.noise_std**2

    # ------------------------------------------------------------------ training
    @classmethod
    def fit(cls, X: object, Y: object, *, restarts: int = 2, rng: np.random.Generator | None = None,
            maxiter: int = 300, verbose: bool = False, bucket: int = DEFAULT_BUCKET,
            init: GPModel | None = None, inducing: object = None, optimize_inducing: bool = False) -> GPModel:
        """Train the hyperparameters by maximising the penalised log marginal likelihood.

        Each output is trained on its own (the outputs are independent): L-BFGS-B (scipy) on the negative
        log marginal likelihood plus :func:`hyper_penalty`, with the exact JAX gradient; the first start is
        pilco's (``ell = std(X)``, ``alpha = std(y)``, ``sn = alpha / 10``, or ``init``'s values), and
        ``restarts`` more starts perturb it by ``exp(N(0, 0.5^2))`` factors; the best result is kept.

        Parameters
        ----------
        X : array_like [N, D]
        Y : array_like [N, E] (or [N])
        restarts : int, default 2
            Extra perturbed starts per output (0: a single start).
        rng : numpy.random.Generator, optional
            Source of the perturbations; ``None`` uses ``default_rng(0)`` (reproducible).
        maxiter : int, default 300
            L-BFGS-B iterations per start.
        verbose : bool, default False
            Print one line per output.
        bucket : int, default 50
            Padding bucket (training and stored factors).
        init : GPModel, optional
            Warm start from another model's hyperparameters (same D and E).
        inducing : int or array_like [M, D], optional
            Train the FITC sparse GP instead, on its own marginal likelihood: ``M`` inducing inputs drawn
            from the data without replacement (with ``rng``), or the given ``Z``; they are held fixed unless
            ``optimize_inducing``.
        optimize_inducing : bool, default False
            With ``inducing``: after the per-output training, optimise the shared inducing inputs jointly with
            all hyperparameters on the summed FITC marginal likelihood (``maxiter`` L-BFGS-B iterations).

        Returns
        -------
        GPModel
            The trained model.

        Warns
        -----
        GPOptimizationWarning
            When no start converged (the best finite point is kept) or none gave a finite value (the
            initial hyperparameters are kept).
        """
        X, Y = _check_data(X, Y)
        if optimize_inducing and inducing is None:
            raise ValueError("optimize_inducing needs inducing (M or Z): it optimises the FITC inducing inputs")
        restarts = positive_int("restarts", restarts, minimum=0)
        maxiter = positive_int("maxiter", maxiter)
        bucket = positive_int("bucket", bucket)
        rng = np.random.default_rng(0) if rng is None else check_rng("rng", rng)
        N, D = X.shape
        E = Y.shape[1]
        std_x = _input_scale(X)
        std_y = _target_scale(Y)
        if init is not None:
            if not isinstance(init, GPModel) or (init.D, init.E) != (D, E):
                raise ValueError(f"init must be a GPModel with D={D}, E={E}")
            bases = [LogHyperparameters(np.log(init.lengthscales[e]), np.log(init.signal_std[e]),
                                        np.log(init.noise_std[e])) for e in range(E)]
        else:
            bases = [LogHyperparameters(np.log(std_x), np.log(std_y[e]), np.log(std_y[e] / 10)) for e in range(E)]
        Z = None
        if inducing is not None:
            if isinstance(inducing, (int, np.integer)) and not isinstance(inducing, bool):
                if not 1 <= inducing <= N:
                    raise ValueError(f"inducing must be between 1 and N = {N} points, got {inducing}")
                Z = X[np.sort(rng.choice(N, int(inducing), replace=False))]
            else:
                Z = as_array("inducing", inducing, (None, D))
        Xp, Yp, mask = _pad_data(X, Y, padded_size(N, bucket))
        fitted: list[LogHyperparameters] = []
        bounds: list[tuple[LogHyperparameters, LogHyperparameters]] = []
        t0 = time.perf_counter()
        with float64():
            Xj, maskj, lsx = jnp.asarray(Xp), jnp.asarray(mask), jnp.asarray(np.log(std_x))
            for e, base in enumerate(bases):
                lo = LogHyperparameters(np.log(std_x) - math.log(1e4), *[np.log(std_y[e]) - math.log(1e6)] * 2)
                hi = LogHyperparameters(np.log(std_x) + math.log(1e4), *[np.log(std_y[e]) + math.log(1e3)] * 2)
                bounds.append((lo, hi))
                lo, hi, x_base = lo.vector(), hi.vector(), base.vector()
                yj = jnp.asarray(Yp[:, e])
                starts = [x_base] + [x_base + 0.5 * rng.standard_normal(D + 2) for _ in range(restarts)]
                best: tuple[float, np.ndarray, bool] | None = None
                for x0 in starts:
                    x0 = np.clip(x0, lo, hi)
                    res = _minimize(Xj, yj, maskj, lsx, x0, lo, hi, maxiter,
                                    None if Z is None else jnp.asarray(Z))
                    if res is not None and (best is None or res[0] < best[0]):
                        best = res
                if best is None:
                    warnings.warn(f"hyperparameter optimisation of output {e} gave no finite objective; "
                                  f"falling back to the initial hyperparameters", GPOptimizationWarning,
                                  stacklevel=2)
                    fitted.append(LogHyperparameters.from_vector(np.clip(x_base, lo, hi)))
                    continue
                if not best[2]:
                    warnings.warn(f"hyperparameter optimisation of output {e} did not converge from any "
                                  f"start; keeping the best point found", GPOptimizationWarning, stacklevel=2)
                hyp = LogHyperparameters.from_vector(best[1])
                fitted.append(hyp)
                if verbose:
                    print(f"GP output {e}: penalised NLML {best[0]:.6g}, ell {np.exp(hyp.log_lengthscales)}, "
                          f"alpha {np.exp(hyp.log_signal_std):.4g}, sn {np.exp(hyp.log_noise_std):.4g} "
                          f"({time.perf_counter() - t0:.2f} s)")
            if optimize_inducing:
                lows, highs = (LogHyperparameters.stack(side) for side in zip(*bounds))
                Z, joint, ok = _optimize_inducing_joint(Z, LogHyperparameters.stack(fitted), Xj, jnp.asarray(Yp),
                                                        maskj, lsx, lows, highs, maxiter)
                if not ok:
                    warnings.warn("the joint optimisation of the inducing inputs did not converge; keeping the "
                                  "best point found", GPOptimizationWarning, stacklevel=2)
                fitted = [joint.output(e) for e in range(E)]
        ell, sf, sn = (np.exp(np.array(field)) for field in zip(*fitted))
        return cls(X, Y, ell, sf, sn, bucket=bucket, inducing=Z)

    # ------------------------------------------------------------------ prediction
    def predict(self, Xs: object, chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of the latent function (no observation noise).

        Parameters
        ----------
        Xs : array_like [N*, D]
        chunk : int, default 8192
            Points per evaluation (bounds the [E, chunk, N] kernel memory).

        Returns
        -------
        mean : ndarray [N*, E]
        var : ndarray [N*, E]
        """
        Xs = as_array("Xs", Xs, (None, self.D))
        chunk = positive_int("chunk", chunk)
        means, vars_ = [], []
        with float64():
            for i in range(0, Xs.shape[0], chunk):
                part = Xs[i:i + chunk]
                if part.shape[0] < chunk and Xs.shape[0] > chunk:   # keep one compiled shape
                    part = np.concatenate([part, np.repeat(part[-1:], chunk - part.shape[0], 0)])
                mu, var = _predict_jit(self.factors, jnp.asarray(part))
                means.append(np.asarray(mu))
                vars_.append(np.asarray(var))
        n = Xs.shape[0]
        if n == 0:
            return np.zeros((0, self.E)), np.zeros((0, self.E))
        return np.concatenate(means)[:n], np.concatenate(vars_)[:n]

    def predict_moments(self, m: object, s: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact moments of the latent ``f(x)`` for ``x ~ N(m, s)``.

        Parameters
        ----------
        m : array_like [D]
        s : array_like [D, D]
            Symmetric positive semi-definite (may be singular).

        Returns
        -------
        M : ndarray [E]
            ``E[f(x)]``.
        S : ndarray [E, E]
            ``Cov[f(x)]`` (signal variance included, noise excluded).
        C : ndarray [D, E]
            ``cov(x, f(x))`` (``= s @ V`` with ``V`` from :func:`moments`).
        """
        m = as_array("m", np.reshape(np.asarray(m, dtype=float), -1) if np.ndim(m) == 0 else m, (self.D,))
        s = as_psd("s", s, self.D)
        with float64():
            M, S, V = _moments_jit(self.factors, jnp.asarray(m), jnp.asarray(s), self.pair_weights)
            M, S, V = np.asarray(M), np.asarray(S), np.asarray(V)
        return M, 0.5 * (S + S.T), s @ V

    # ------------------------------------------------------------------ persistence
    def _arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        arrays = {prefix + "X": self.X, prefix + "Y": self.Y, prefix + "lengthscales": self.lengthscales,
                  prefix + "signal_std": self.signal_std, prefix + "noise_std": self.noise_std}
        if self.inducing is not None:
            arrays[prefix + "inducing"] = self.inducing
        return arrays

    def _meta(self) -> dict[str, Any]:
        return {"N": self.N, "D": self.D, "E": self.E, "bucket": self.bucket,
                "log_marginal_likelihood": self.log_marginal_likelihood}

    @classmethod
    def _from_arrays(cls, data: Any, meta: dict[str, Any], prefix: str = "") -> GPModel:
        return cls(data[prefix + "X"], data[prefix + "Y"], data[prefix + "lengthscales"],
                   data[prefix + "signal_std"], data[prefix + "noise_std"], bucket=int(meta["bucket"]),
                   inducing=data.get(prefix + "inducing"))

    def save(self, path: str | Path) -> Path:
        """Write the data and hyperparameters to ``path`` (``.npz`` with a JSON ``metadata`` entry).

        Returns
        -------
        Path
            The file written (``.npz`` appended when missing).
        """
        return _io.save(path, "GPModel", self._arrays(), self._meta())

    @classmethod
    def load(cls, path: str | Path) -> GPModel:
        """Read a model written by :meth:`save` (the factors are recomputed; no pickle)."""
        data, meta = _io.read(path, "GPModel")
        _io.require(_io.resolve(path), data, meta, ("X", "Y", "lengthscales", "signal_std", "noise_std"),
                    ("bucket",))
        return cls._from_arrays(data, meta)

    def __repr__(self) -> str:
        sparse = "" if self.inducing is None else f", FITC M={len(self.inducing)}"
        return (f"GPModel(N={self.N}, D={self.D}, E={self.E}{sparse}, "
                f"log_marginal_likelihood={self.log_marginal_likelihood:.4g})")


def load(path: str | Path) -> GPModel:
    """Load a :class:`GPModel` written by :meth:`GPModel.save`."""
    return GPModel.load(path)
