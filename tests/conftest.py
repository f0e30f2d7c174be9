"""Test-session set-up.

- JAX's persistent compilation cache, so that a second test run does not recompile.
- JAX's in-memory caches are cleared after each test module. XLA's CPU executables stay mapped into the
  process while JAX caches them (about 1500-2000 memory maps per learner shape), and the whole suite
  compiles enough shapes to reach Linux's default limit of 65530 maps per process (``vm.max_map_count``),
  where LLVM can no longer allocate memory for code and the process aborts. A later module that needs an
  executable again loads it from the persistent cache.
"""

import gc

import jax
import pytest

from gptrack_ctrl.compilation_cache import enable_compilation_cache

enable_compilation_cache()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    jax.clear_caches()
    gc.collect()
