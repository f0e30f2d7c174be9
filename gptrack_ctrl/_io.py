"""The one save/load layout: a numpy ``.npz`` of named arrays plus one JSON ``metadata`` entry, no pickle.

The metadata is a JSON object with the saved ``class`` (a kind of the registry below), the layout's
``format_version`` and the scalars of that class. ``path`` may be given with or without the ``.npz``
suffix, on save and on load alike. A damaged or foreign file is a ``ValueError`` that names the path.
"""

from __future__ import annotations

import importlib
import inspect
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

METADATA_KEY = "metadata"
FORMAT_VERSION = 1

#: kind -> (module, class) of every class that saves in this layout; ``cls.load(path)`` reads it back
KINDS: dict[str, tuple[str, str]] = {
    "GPModel": ("gptrack_ctrl.gp", "GPModel"),
    "DynamicsModel": ("gptrack_ctrl.dynamics", "DynamicsModel"),
    "LQTracker": ("gptrack_ctrl.lq", "LQTracker"),
    "LearnedTracker": ("gptrack_ctrl.regulator", "LearnedTracker"),
    "LinearPolicy": ("gptrack_ctrl.policies", "LinearPolicy"),
    "QuadraticPolicy": ("gptrack_ctrl.policies", "QuadraticPolicy"),
    "SaturatedLinearPolicy": ("gptrack_ctrl.policies", "SaturatedLinearPolicy"),
    "SaturatedQuadraticPolicy": ("gptrack_ctrl.policies", "SaturatedQuadraticPolicy"),
    "NestedSaturatedPolicy": ("gptrack_ctrl.policies", "NestedSaturatedPolicy"),
    "NestedQuadraticPolicy": ("gptrack_ctrl.policies", "NestedQuadraticPolicy"),
    "KalmanObserver": ("gptrack_ctrl.estimate", "KalmanObserver"),
    "UnscentedObserver": ("gptrack_ctrl.estimate", "UnscentedObserver"),
    "OutputFeedback": ("gptrack_ctrl.estimate", "OutputFeedback"),
    "ReferenceGovernor": ("gptrack_ctrl.governor", "ReferenceGovernor"),
}


def npz_path(path: str | Path) -> Path:
    """``path`` with the ``.npz`` suffix appended when missing (what :func:`numpy.savez` writes)."""
    path = Path(path)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def save(path: str | Path, kind: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Write ``arrays`` and the JSON metadata ``{"class": kind, "format_version": 1, **meta}``.

    Returns
    -------
    pathlib.Path
        The file written (``.npz`` appended when missing).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; expected one of {sorted(KINDS)}")
    if METADATA_KEY in arrays:
        raise ValueError(f"{METADATA_KEY!r} is reserved for the metadata entry")
    path = npz_path(path)
    header = json.dumps({"class": kind, "format_version": FORMAT_VERSION, **meta}, allow_nan=False)
    np.savez(path, **{METADATA_KEY: np.array(header)}, **arrays)
    return path


def resolve(path: str | Path) -> Path:
    """The existing file ``path`` or ``path.npz``; ``FileNotFoundError`` naming both when neither exists."""
    path = Path(path)
    if path.is_file():
        return path
    if npz_path(path).is_file():
        return npz_path(path)
    raise FileNotFoundError(f"no file {path}" + ("" if path.suffix == ".npz" else f" or {npz_path(path)}"))


def read(path: str | Path, kind: str | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`save`: ``(arrays, metadata)``.

    Parameters
    ----------
    path : str or Path
        With or without the ``.npz`` suffix.
    kind : str, optional
        Expected ``class``; another one is a ``ValueError``.

    Raises
    ------
    FileNotFoundError
        If neither ``path`` nor ``path.npz`` exists.
    ValueError
        If the file is not an intact ``.npz`` of this layout (truncated, text, broken JSON, another class or
        format version); the message names the path.
    """
    path, what = resolve(path), kind or "gptrack_ctrl"
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: np.array(npz[name]) for name in npz.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise ValueError(f"{path} is not a readable {what} .npz file (damaged or foreign: {exc})") from exc
    if METADATA_KEY not in arrays:
        raise ValueError(f"{path} has no {METADATA_KEY!r} entry: not a {what} file written by gptrack_ctrl")
    try:
        meta = json.loads(str(arrays.pop(METADATA_KEY)))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a {what} file, its {METADATA_KEY!r} entry is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict) or "class" not in meta:
        raise ValueError(f"{path}: not a {what} file, its {METADATA_KEY!r} entry does not name the saved class")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: a {meta['class']} file of format_version {meta.get('format_version')!r}; "
                         f"this version reads {FORMAT_VERSION}")
    if kind is not None and meta["class"] != kind:
        raise ValueError(f"{path} holds a {meta['class']!r}, not a {kind}")
    return arrays, meta


def require(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any], names: tuple[str, ...],
            keys: tuple[str, ...]) -> None:
    """``ValueError`` naming ``path`` unless every array of ``names`` and metadata entry of ``keys`` is there."""
    missing = [n for n in names if n not in arrays] + [k for k in keys if k not in meta]
    if missing:
        raise ValueError(f"{path}: the {meta.get('class')} file lacks {missing}")


def nest(name: str, obj: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and metadata of a saved member ``obj`` of another object, its arrays keyed ``name.array``.

    ``obj`` has ``_saved() -> (kind, arrays, meta)`` (a ``TypeError`` naming the controllers that save
    otherwise); the member's metadata carries its ``class``.
    """
    if not hasattr(obj, "_saved"):
        raise TypeError(f"cannot save a {type(obj).__name__}: the controllers that save are LQTracker, "
                        "LearnedTracker and ReferenceGovernor (an NMPCTracker holds a compiled solver: build it "
                        "again with design_nmpc_tracker)")
    kind, arrays, meta = obj._saved()
    return {f"{name}.{key}": value for key, value in arrays.items()}, {"class": kind, **meta}


def load_as(cls: Any, path: str | Path, kind: str, *args: Any) -> Any:
    """Read a file of ``kind`` written by :func:`save` and rebuild it with ``cls._from_saved(path, arrays, meta,
    *args)``: the body of every class's ``load``."""
    arrays, meta = read(path, kind)
    return cls._from_saved(resolve(path), arrays, meta, *args)


def unnest(path: Path, name: str, arrays: dict[str, np.ndarray], meta: dict[str, Any], **kwargs: Any) -> Any:
    """Rebuild the member ``name`` written by :func:`nest` with its class's ``_from_saved(path, arrays, meta)``."""
    member = meta.get(name)
    if not isinstance(member, dict) or member.get("class") not in KINDS:
        raise ValueError(f"{path}: the {meta.get('class')} file has no readable member {name!r}")
    prefix = name + "."
    own = {key[len(prefix):]: value for key, value in arrays.items() if key.startswith(prefix)}
    module, cls = KINDS[member["class"]]
    return getattr(importlib.import_module(module), cls)._from_saved(path, own, member, **kwargs)


def load(path: str | Path, **options: Any) -> Any:
    """Read anything the package saved, as the object of the class that saved it.

    Parameters
    ----------
    path : str or Path
        With or without ``.npz``.
    **options
        Passed on to that class's ``load``, e.g. ``step=plant.step`` for an unscented observer (or an
        output-feedback controller holding one) whose transition is code and was not saved.

    Examples
    --------
    >>> import tempfile, numpy as np, gptrack_ctrl
    >>> from gptrack_ctrl import CartPole, LinearReference, cart_position_map, design_lq_tracker
    >>> plant = CartPole()
    >>> ref = LinearReference.first_order(0.98, 0.6, cart_position_map(plant.n))
    >>> lq = design_lq_tracker(plant.linearize(), 2, Q=np.eye(4), R=1e-2, reference=ref)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     back = gptrack_ctrl.load(lq.save(f"{d}/lq"))
    >>> np.array_equal(back.K, lq.K)
    True
    """
    _, meta = read(path)
    if meta["class"] not in KINDS:
        raise ValueError(f"{path} holds a {meta['class']!r}, which this version cannot read; "
                         f"known: {sorted(KINDS)}")
    module, name = KINDS[meta["class"]]
    cls = getattr(importlib.import_module(module), name)
    try:
        inspect.signature(cls.load).bind(path, **options)
    except TypeError:
        raise TypeError(f"{path} holds a {meta['class']}, whose load takes no {sorted(options)}") from None
    return cls.load(resolve(path), **options)
