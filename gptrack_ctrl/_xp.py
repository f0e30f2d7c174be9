"""Pick the array namespace of the arguments, so one piece of array code runs on numpy and in JAX traces."""

from __future__ import annotations

import sys
from types import ModuleType

import numpy as np


def namespace(*arrays: object) -> ModuleType:
    """Return ``jax.numpy`` if any argument is a JAX array or tracer, else ``numpy``.

    JAX is only imported when it is already loaded, so the numpy path never pays its import cost.
    """
    if "jax" in sys.modules:
        import jax
        import jax.numpy as jnp

        if any(isinstance(a, jax.Array) for a in arrays):
            return jnp
    return np
