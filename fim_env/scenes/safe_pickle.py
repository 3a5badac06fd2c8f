"""Load pickled scenario dicts without running arbitrary code.

``pickle.load`` executes whatever callable a pickle names, so a downloaded ``.pkl`` can run ``os.system``.
:func:`safe_load_pickle` uses an unpickler whose ``find_class`` admits only the globals that plain data needs:
numpy array / dtype / scalar reconstruction and a few builtin containers. ScenarioNet scenario dicts
reference only ``numpy.core.multiarray._reconstruct``, ``numpy.ndarray`` and ``numpy.dtype``.
"""

from __future__ import annotations

import _codecs
import collections
import pickle
from os import PathLike
from typing import Any

import numpy as np
from numpy._core import multiarray as _np_multiarray
from numpy._core import numeric as _np_numeric

from fim_env.errors import FiMDataError

_ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy._core.multiarray", "_reconstruct"): _np_multiarray._reconstruct,
    ("numpy._core.multiarray", "scalar"): _np_multiarray.scalar,
    ("numpy._core.numeric", "_frombuffer"): _np_numeric._frombuffer,  # protocol-5 array pickles
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytes"): bytes,
    ("builtins", "bytearray"): bytearray,
    ("builtins", "slice"): slice,
    ("builtins", "range"): range,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _codecs.encode,  # bytes in protocol-2 pickles
}
"""Every global a pickle may name, resolved here (never imported by name from the stream)."""


class _RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that refuses every global outside :data:`_ALLOWED`."""

    def __init__(self, file: Any, path: str) -> None:
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        """Resolve ``module.name`` from the allow-list (``numpy.core`` read as ``numpy._core``).

        Raises:
            FiMDataError: For any other global.

        """
        key = (module, name)
        if module.startswith("numpy.core."):
            key = ("numpy._core" + module[len("numpy.core") :], name)
        elif module == "__builtin__":  # protocol 0-2 pickles name Python 2's module
            key = ("builtins", name)
        if key not in _ALLOWED:
            raise FiMDataError(
                self._path, "pickle global", "only plain containers and numpy arrays", f"{module}.{name}"
            )
        return _ALLOWED[key]


def safe_load_pickle(path: str | PathLike[str]) -> object:
    """Unpickle ``path`` admitting only plain containers, builtin scalars and numpy arrays/scalars.

    Args:
        path: The pickle file.

    Returns:
        The unpickled object (for ScenarioNet: a dict of dicts, lists, strings, numbers and arrays).

    Raises:
        FiMDataError: If the file is missing or unreadable, is not a complete pickle stream, or names a global
            (``os.system``, ``builtins.eval``, a class, ...) outside the allow-list. Nothing the stream names is
            called before that check.

    """
    where = str(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise FiMDataError(where, "file", "a readable pickle file", f"{type(exc).__name__}: {exc}") from exc
    with fh:
        try:
            return _RestrictedUnpickler(fh, where).load()
        except FiMDataError:
            raise
        except Exception as exc:  # truncated / garbage streams raise many kinds of errors
            raise FiMDataError(where, "pickle", "a complete pickle stream", f"{type(exc).__name__}: {exc}") from exc
