"""Load pickled scenario dicts without running arbitrary code or allocating more than the file holds.

``pickle.load`` executes whatever callable a pickle names, so a downloaded ``.pkl`` can run ``os.system``.
:func:`safe_load_pickle` uses an unpickler whose ``find_class`` admits only the globals that plain data needs:
numpy array / dtype / scalar reconstruction and a few builtin containers. ScenarioNet scenario dicts
reference only ``numpy.core.multiarray._reconstruct``, ``numpy.ndarray`` and ``numpy.dtype``.

A few bytes can also ask for gigabytes: ``bytearray(2500000000)``, a memo index of 2**28 (the C unpickler
allocates a memo list that long), an array state claiming 2**29 object elements; and a hand-made dtype state
can make numpy crash. So the file is read whole (at most :data:`~fim_env.scenes.checks.MAX_FILE_BYTES`) and
unpickled by the pure-Python unpickler (its memo is a dict; it is slower than the C one, about 0.2 s for a
4 MB nuScenes scene), no admitted callable takes a size, every array holds at most as many bytes and
elements as the file itself, and a dtype takes only a state numpy itself would write.
"""

from __future__ import annotations

import _codecs
import collections
import io
import pickle
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
from numpy._core import multiarray as _np_multiarray
from numpy._core import numeric as _np_numeric

from fim_env.errors import FiMDataError
from fim_env.scenes.checks import check_file_size, describe, is_integer


class _RefusedError(Exception):
    """A stream that asks for something the unpickler does not do (turned into a FiMDataError)."""


class _NdarrayType:
    """Stands in for ``numpy.ndarray`` in a stream, so that the stream cannot call it with a shape."""

    def __repr__(self) -> str:
        return "numpy.ndarray"

    def __call__(self, *args: object) -> None:
        raise _RefusedError("calling numpy.ndarray (it allocates the shape it is given)")


_NDARRAY = _NdarrayType()


def _reconstruct(subtype: object, shape: object, dtype: object) -> np.ndarray:
    """``numpy._core.multiarray._reconstruct`` for empty plain arrays only (their data comes with BUILD)."""
    if subtype is not _NDARRAY or shape != (0,):
        name = repr(subtype) if subtype is _NDARRAY else describe(subtype)
        raise _RefusedError(f"_reconstruct({name}, {describe(shape)}, ...), not of an empty ndarray")
    return _np_multiarray._reconstruct(np.ndarray, shape, dtype)


def _dtype(spec: object, align: object = False, copy: object = False) -> np.dtype:
    if not isinstance(spec, str):  # dtype pickles name a type string; anything else is hand-made
        raise _RefusedError(f"numpy.dtype({describe(spec)})")
    return np.dtype(spec, align=bool(align), copy=bool(copy))


def _bytes(*args: object) -> bytes:
    if args:  # bytes(n) allocates n bytes; pickles only ever call bytes() for b""
        raise _RefusedError(f"bytes({', '.join(describe(a) for a in args)})")
    return b""


def _encode(obj: object, encoding: object = "utf-8") -> bytes:
    if not isinstance(obj, str) or encoding not in ("latin1", "latin-1"):  # protocol-2 pickles of bytes
        raise _RefusedError(f"_codecs.encode({describe(obj)}, {describe(encoding)})")
    return _codecs.encode(obj, encoding)


class _DefaultFactory:
    """Stands in for a builtin type named as a ``defaultdict``'s default factory: a name, never called."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return f"builtins.{self.name}"

    def __call__(self, *args: object) -> None:
        raise _RefusedError(f"calling {self!r} (admitted only as a defaultdict factory)")


def _defaultdict(*args: object) -> dict:
    """``collections.defaultdict`` read as a plain dict of its items, so no factory is ever called.

    ScenarioNet's summaries hold ``defaultdict(int)`` counters (``num_moving_objects_each_type``).
    """
    if len(args) > 1:
        raise _RefusedError(f"defaultdict({', '.join(describe(a) for a in args)})")
    return {}


_ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "scalar"): _np_multiarray.scalar,
    ("numpy._core.numeric", "_frombuffer"): _np_numeric._frombuffer,  # protocol-5 array pickles (a view)
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _dtype,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytes"): _bytes,
    ("builtins", "slice"): slice,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("collections", "defaultdict"): _defaultdict,
    # Default factories of those defaultdicts ("long" is how protocol 2 names int).
    **{("builtins", name): _DefaultFactory(name) for name in ("int", "long", "float", "list", "dict", "str")},
    # MetaDrive's ScenarioDescription is a dict subclass without attributes of its own; a converter that skips
    # its to_dict() pickles instances of it, read here as plain dicts.
    ("metadrive.scenario.scenario_description", "ScenarioDescription"): dict,
    ("_codecs", "encode"): _encode,  # bytes in protocol-2 pickles
}
"""Every global a pickle may name, resolved here (never imported by name from the stream). ``bytearray``
and ``range`` are not admitted: both take a size (``set(range(10**12))``)."""


class _RestrictedUnpickler(pickle._Unpickler):
    """A pure-Python unpickler that refuses every global outside :data:`_ALLOWED` and oversized arrays."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, data: bytes, path: str) -> None:
        super().__init__(io.BytesIO(data))
        self._path = path
        self._size = len(data)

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

    def _load_build(self) -> None:
        state = self.stack.pop()
        inst = self.stack[-1]
        if isinstance(inst, np.ndarray):
            self._check_array_state(state)
            inst.__setstate__(state)
        elif isinstance(inst, np.dtype):
            # numpy trusts a dtype state's flags and item size (a string dtype can claim to hold objects, and
            # then crash the process): only the state numpy itself writes for such a dtype is admitted
            if not isinstance(state, tuple) or len(state) < 2 or _canonical_dtype_state(inst, state) != state:
                raise _RefusedError(f"a dtype state {describe(state)} that numpy would not write for {inst}")
            inst.__setstate__(state)
        else:  # nothing else admitted needs BUILD; it would set attributes
            raise _RefusedError(f"setting the state of a {type(inst).__name__}")

    dispatch[pickle.BUILD[0]] = _load_build

    def _check_array_state(self, state: object) -> None:
        """Refuse an array state whose shape asks for more elements or bytes than the file holds."""
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise _RefusedError(f"an ndarray state {describe(state)}")
        shape, dtype, _, data = state[-4:]
        if not isinstance(shape, tuple) or not all(is_integer(d) and d >= 0 for d in shape):
            raise _RefusedError(f"an ndarray shape {describe(shape)}")
        if not isinstance(dtype, np.dtype):
            raise _RefusedError(f"an ndarray dtype {describe(dtype)}")
        size = 1
        for dim in shape:
            size *= int(dim)
        if size > self._size or size * dtype.itemsize > self._size:
            raise _RefusedError(f"an ndarray of shape {list(shape)} and dtype {dtype} in a {self._size}-byte file")
        if dtype.hasobject:  # numpy allocates the object array before it checks the list's length
            if not isinstance(data, list) or len(data) != size:
                raise _RefusedError(f"object ndarray data {describe(data)} for {size} elements")


def _canonical_dtype_state(dtype: np.dtype, state: tuple) -> tuple | None:
    """The state numpy writes for the dtype that ``state`` describes (``dtype`` made from its type string).

    None where ``state`` describes no dtype numpy can build (then the caller refuses it).
    """
    try:
        if dtype.kind in "mM" and len(state) == 9:  # datetimes carry their unit as metadata
            unit, count = state[8][1][:2]
            target = np.dtype(f"{dtype.str[1:3]}[{int(count)}{unit.decode('ascii')}]")
        elif dtype.kind != "V":
            target = dtype
        elif state[2] is not None:  # a subarray dtype: (base, shape)
            target = np.dtype((state[2][0], state[2][1]))
        elif state[3] is not None:  # structured: names and fields (dtype, offset); titles are not admitted
            names, fields = state[3], state[4]
            spec = {
                "names": list(names),
                "formats": [fields[n][0] for n in names],
                "offsets": [fields[n][1] for n in names],
                "itemsize": state[5],
            }
            target = np.dtype(spec, align=bool(state[7] & 0x80))  # NPY_ALIGNED_STRUCT
        else:
            target = np.dtype(f"V{int(state[5])}")
        canonical = target.__reduce__()[2]
    except Exception:  # any malformed piece: no such dtype
        return None
    if dtype.kind != "V" and state[1] in ("<", ">", "|", "="):  # a byte order is all a plain type may change
        canonical = (canonical[0], state[1], *canonical[2:])
    return canonical


def safe_load_pickle(path: str | PathLike[str]) -> object:
    """Unpickle ``path`` admitting only plain containers, builtin scalars and numpy arrays/scalars.

    Args:
        path: The pickle file.

    Returns:
        The unpickled object (for ScenarioNet: a dict of dicts, lists, strings, numbers and arrays).

    Raises:
        FiMDataError: If the file is missing, unreadable or larger than ``MAX_FILE_BYTES``, is not a complete
            pickle stream, names a global (``os.system``, ``builtins.eval``, a class, ...) outside the
            allow-list, or asks for more memory than the file holds. Nothing the stream names is called
            before that check.

    """
    where = str(path)
    check_file_size(Path(path), "file", "pickle file")
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise FiMDataError(where, "file", "a readable pickle file", f"{type(exc).__name__}: {exc}") from exc
    try:
        return _RestrictedUnpickler(data, where).load()
    except FiMDataError:
        raise
    except _RefusedError as exc:
        raise FiMDataError(where, "pickle", "plain data no larger than the file", str(exc)) from exc
    except Exception as exc:  # truncated / garbage / too deep streams raise many kinds of errors
        raise FiMDataError(where, "pickle", "a complete pickle stream", f"{type(exc).__name__}: {exc}") from exc
