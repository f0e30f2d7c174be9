"""Argument checks shared by the public functions (errors name the argument and the expected shape)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Shape = Sequence[int | None]


def as_array(name: str, value: object, shape: Shape | None = None, *, finite: bool = True) -> np.ndarray:
    """Return ``value`` as a float64 array, checking its shape and that it is finite.

    Parameters
    ----------
    name : str
        Argument name used in error messages.
    value : array_like
        The value to convert.
    shape : sequence of int or None, optional
        Expected shape; ``None`` entries match any length.
    finite : bool, default True
        Reject NaN and inf entries.

    Raises
    ------
    TypeError
        If ``value`` cannot be converted to a float array.
    ValueError
        If the shape does not match or the array holds NaN/inf.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a real array, got {type(value).__name__}") from exc
    if shape is not None:
        expected = tuple(shape)
        ok = arr.ndim == len(expected) and all(e is None or e == s for e, s in zip(expected, arr.shape))
        if not ok:
            pretty = "[" + ", ".join("*" if e is None else str(e) for e in expected) + "]"
            raise ValueError(f"{name} must have shape {pretty}, got {list(arr.shape)}")
    if finite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def as_vector(name: str, value: object, size: int | None = None) -> np.ndarray:
    """Return a 1-D float64 array of length ``size`` (a scalar is accepted when ``size == 1``)."""
    arr = np.asarray(value, dtype=float) if np.isscalar(value) else value
    if np.ndim(arr) == 0 and size in (None, 1):
        arr = np.reshape(arr, (1,))
    return as_array(name, arr, (size,))


def as_nonnegative(name: str, value: object, size: int) -> np.ndarray:
    """Return a finite, non-negative float64 vector of length ``size``; a scalar is broadcast to it."""
    arr = as_array(name, np.full(size, np.asarray(value, dtype=float)) if np.ndim(value) == 0 else value, (size,),
                   finite=False)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return arr


def state_indices(name: str, value: object, n: int) -> np.ndarray:
    """Return distinct state indices in ``[0, n)`` as a sorted int vector (empty allowed)."""
    idx = np.asarray(value, dtype=int).ravel()
    if idx.size and (idx.min() < 0 or idx.max() >= n or np.unique(idx).size != idx.size):
        raise ValueError(f"{name} must be distinct indices in [0, {n}), got {idx.tolist()}")
    return np.sort(idx)


def nonnegative_float(name: str, value: object) -> float:
    """Return a finite, non-negative scalar as a float."""
    if np.ndim(value) != 0 or isinstance(value, bool):
        raise ValueError(f"{name} must be a finite scalar >= 0, got {value!r}")
    return float(as_nonnegative(name, value, 1)[0])


def as_square(name: str, value: object, size: int | None = None) -> np.ndarray:
    """Return a square float64 matrix of side ``size``."""
    arr = as_array(name, np.atleast_2d(np.asarray(value, dtype=float)) if np.ndim(value) < 2 else value)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or (size is not None and arr.shape[0] != size):
        side = "q" if size is None else str(size)
        raise ValueError(f"{name} must be a square matrix of shape [{side}, {side}], got {list(arr.shape)}")
    return arr


def as_psd(name: str, value: object, size: int | None = None, tol: float = 1e-9) -> np.ndarray:
    """Return a symmetric positive semi-definite matrix of side ``size``."""
    arr = as_square(name, value, size)
    if not np.allclose(arr, arr.T, atol=1e-10 * max(1.0, float(np.abs(arr).max(initial=0.0)))):
        raise ValueError(f"{name} must be symmetric")
    arr = 0.5 * (arr + arr.T)
    if arr.size and np.linalg.eigvalsh(arr).min() < -tol * max(1.0, float(np.abs(arr).max())):
        raise ValueError(f"{name} must be positive semi-definite")
    return arr


def output_matrix(name: str, value: object, n: int) -> np.ndarray:
    """Return an output matrix ``C`` [n_y, n] with ``1 <= n_y`` rows, none of them zero (a row vector is [1, n])."""
    arr = as_array(name, value)
    arr = as_array(name, arr[None, :] if arr.ndim == 1 else arr, (None, n))
    if arr.shape[0] == 0 or np.any(np.all(arr == 0, axis=1)):
        raise ValueError(f"{name} must have shape [n_y, {n}] with n_y >= 1 and no zero row, got {list(arr.shape)}")
    return arr


def positive_std(name: str, value: object, size: int) -> np.ndarray:
    """Return a standard deviation per component [size] from a positive scalar or vector."""
    arr = np.broadcast_to(np.asarray(value, dtype=float), (size,)) if np.ndim(value) == 0 else value
    arr = as_array(name, arr, (size,))
    if np.any(arr <= 0):
        raise ValueError(f"{name} must be positive (a scalar or a vector of shape [{size}]), got {arr.tolist()}")
    return np.array(arr)


def positive_int(name: str, value: object, minimum: int = 1) -> int:
    """Return ``value`` as an int no smaller than ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_rng(name: str, rng: object) -> np.random.Generator:
    """Require a ``numpy.random.Generator`` (randomness only through explicit generators)."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"{name} must be a numpy.random.Generator (np.random.default_rng(seed)), "
                        f"got {type(rng).__name__}")
    return rng


def seeded_rng(name: str, rng: object) -> np.random.Generator:
    """Return a ``numpy.random.Generator`` from a Generator or an int seed (``numpy.random.default_rng(seed)``):
    what the functions that draw whole experiments take. ``None`` is refused, so that a run is always
    reproducible."""
    if rng is None:
        raise TypeError(f"{name} must be a numpy.random.Generator or an int seed, got None")
    return as_rng(name, rng)


def as_rng(name: str, rng: object) -> np.random.Generator:
    """Return a ``numpy.random.Generator`` from a Generator, an int seed, or ``None`` (fresh OS entropy).

    The same int gives the same stream (``numpy.random.default_rng(seed)``).
    """
    if rng is None or (isinstance(rng, (int, np.integer)) and not isinstance(rng, bool)):
        if rng is not None and rng < 0:
            raise ValueError(f"{name} must be a non-negative int seed, got {rng}")
        return np.random.default_rng(None if rng is None else int(rng))
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"{name} must be a numpy.random.Generator, an int seed or None, got {type(rng).__name__}")
    return rng


def is_sample_period(dt: object) -> bool:
    """True for a sample period in s; python-control's ``True`` (and ``None``) mean an unspecified one."""
    return isinstance(dt, (int, float, np.integer, np.floating)) and not isinstance(dt, bool) and dt > 0


def read_only_copy(arr: object) -> np.ndarray:
    """A float64 copy of ``arr`` that cannot be written to (the stored parameters of policies and costs)."""
    out = np.array(arr, dtype=float)
    out.setflags(write=False)
    return out
