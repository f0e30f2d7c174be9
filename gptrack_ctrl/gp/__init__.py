r"""Multi-output squared-exponential ARD Gaussian process with exact moment matching at Gaussian inputs.

The model, ``E`` independent SE-ARD GPs on shared inputs, is stated in :mod:`~gptrack_ctrl.gp.factors`.

One job per module:

- :mod:`~gptrack_ctrl.gp.kernel`: the SE-ARD kernel and latent predictions (:func:`se_kernel`,
  :func:`predict_latent`);
- :mod:`~gptrack_ctrl.gp.factors`: the factors pytree :class:`GPFactors` (``beta``, ``iK``), their
  computation and padding (:func:`compute_factors`, :func:`pad_factors`, :func:`padded_size`);
- :mod:`~gptrack_ctrl.gp.moments`: exact moment matching at a Gaussian input (:func:`moments`,
  :func:`pair_weights`);
- :mod:`~gptrack_ctrl.gp.training`: the penalised marginal likelihood (:class:`LogHyperparameters`,
  :func:`neg_log_marginal_likelihood`, :func:`hyper_penalty`);
- :mod:`~gptrack_ctrl.gp.sparse`: the FITC sparse GP as factors of the same form
  (:func:`compute_sparse_factors`, :func:`fitc_neg_log_marginal_likelihood`);
- :mod:`~gptrack_ctrl.gp.exact`: the numpy-facing model :class:`GPModel` (exact, or FITC with
  ``inducing=Z``).

The kernel, factors, moments and training functions are pure, jit-able JAX, which the propagation calls
inside its own ``lax.scan``; the sparse module's factors and marginal likelihood run one compiled call
per output.
"""

from .exact import GPModel, load
from .factors import DEFAULT_BUCKET, JITTERS, GPFactors, GPJitterWarning, compute_factors, pad_factors, padded_size
from .kernel import predict_latent, se_kernel
from .moments import moments, pair_weights
from .sparse import compute_sparse_factors, fitc_neg_log_marginal_likelihood
from .training import GPOptimizationWarning, LogHyperparameters, hyper_penalty, neg_log_marginal_likelihood

__all__ = [
    "DEFAULT_BUCKET",
    "GPFactors",
    "GPJitterWarning",
    "GPModel",
    "GPOptimizationWarning",
    "JITTERS",
    "LogHyperparameters",
    "compute_factors",
    "compute_sparse_factors",
    "fitc_neg_log_marginal_likelihood",
    "hyper_penalty",
    "load",
    "moments",
    "neg_log_marginal_likelihood",
    "pad_factors",
    "padded_size",
    "pair_weights",
    "predict_latent",
    "se_kernel",
]
