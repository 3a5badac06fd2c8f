"""The restricted unpickler: plain data round-trips, anything that names code is refused before it runs."""

from __future__ import annotations

import builtins
import collections
import os
import pickle
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest

from fim_env.errors import FiMDataError
from fim_env.scenes.safe_pickle import safe_load_pickle


class _Exploit:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _dump(path: Path, obj, protocol: int = pickle.DEFAULT_PROTOCOL) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def test_os_system_is_refused_and_never_runs(tmp_path):
    target = tmp_path / "pwned"
    pkl = _dump(tmp_path / "evil.pkl", {"a": _Exploit(os.system, f"touch {target}")})
    with pytest.raises(FiMDataError, match="pickle global") as info:
        safe_load_pickle(pkl)
    assert info.value.field == "pickle global"
    assert info.value.expected == "only plain containers and numpy arrays"
    assert info.value.found.endswith(".system")  # posix.system on Linux
    assert info.value.file == str(pkl)
    assert not target.exists()


@pytest.mark.parametrize(
    ("exploit", "found"),
    [
        (_Exploit(builtins.eval, "1 + 1"), "builtins.eval"),
        (_Exploit(builtins.getattr, "text", "upper"), "builtins.getattr"),
        (_Exploit(subprocess.Popen, ["true"]), "subprocess.Popen"),
        (_Exploit(collections.Counter, "abc"), "collections.Counter"),  # harmless, but not on the list
    ],
)
def test_other_globals_are_refused(tmp_path, exploit, found):
    pkl = _dump(tmp_path / "evil.pkl", [1, exploit])
    with pytest.raises(FiMDataError, match="only plain containers and numpy arrays") as info:
        safe_load_pickle(pkl)
    assert info.value.found == found


def _plain_data() -> dict:
    return {
        "f": np.linspace(0.0, 1.0, 7).reshape(7, 1),
        "i": np.arange(12, dtype=np.int32).reshape(3, 4).T,  # non-contiguous
        "b": np.array([True, False, True]),
        "u": np.array(["ab", "c"]),
        "o": np.array([1, "a", None, (2, 3)], dtype=object),
        "s": np.array([(1.5, 2), (3.0, -4)], dtype=[("x", "<f4"), ("n", "<i8")]),
        "empty": np.zeros((0, 3)),
        "scalars": [np.float64(1.25), np.int64(-3), np.bool_(True), np.float32(0.5)],
        "py": {"t": (1, 2.0, "x", None, b"raw"), "set": {1, 2}, "fs": frozenset({"a"}), "c": 1 + 2j},
        "od": collections.OrderedDict([("z", 1), ("a", 2)]),
    }


def _assert_same(a, b):
    assert type(a) is type(b)
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tolist() == b.tolist()
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        assert a == b


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_plain_data_round_trips_exactly(tmp_path, protocol):
    data = _plain_data()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = safe_load_pickle(_dump(tmp_path / "ok.pkl", data, protocol))
    _assert_same(data, loaded)


def test_numpy_core_alias_loads_without_deprecation_warning(tmp_path):
    raw = pickle.dumps({"a": np.arange(4.0), "s": np.float64(2.5)}, protocol=2)  # text GLOBAL opcodes
    assert b"numpy._core.multiarray" in raw
    pkl = tmp_path / "old.pkl"
    pkl.write_bytes(raw.replace(b"numpy._core.multiarray", b"numpy.core.multiarray"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = safe_load_pickle(pkl)
    np.testing.assert_array_equal(loaded["a"], np.arange(4.0))
    assert loaded["s"] == np.float64(2.5)


def test_real_scenarionet_file_loads_without_warning(shared_data):
    files = sorted((shared_data / "nuscenes_scenarionet").rglob("*.pkl"))
    if not files:
        pytest.skip("no ScenarioNet sample files")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = safe_load_pickle(files[0])
    assert {"tracks", "metadata", "map_features", "length"} <= set(data)


@pytest.mark.parametrize(
    "content",
    [b"", b"this is not a pickle at all", b"\x80\x04\x95garbage\xff\xfe", bytes(range(256))],
    ids=["empty", "text", "bad-frame", "bytes"],
)
def test_garbage_is_a_data_error(tmp_path, content):
    pkl = tmp_path / "bad.pkl"
    pkl.write_bytes(content)
    with pytest.raises(FiMDataError, match="bad.pkl"):
        safe_load_pickle(pkl)


@pytest.mark.parametrize("keep", [0.1, 0.5, 0.9, -1])
def test_truncated_pickle_is_a_data_error(tmp_path, keep):
    raw = pickle.dumps(_plain_data(), protocol=4)
    pkl = tmp_path / "cut.pkl"
    pkl.write_bytes(raw[: int(len(raw) * keep)] if keep > 0 else raw[:-1])
    with pytest.raises(FiMDataError, match="pickle stream"):
        safe_load_pickle(pkl)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(FiMDataError, match="readable pickle file"):
        safe_load_pickle(tmp_path / "nope.pkl")
    with pytest.raises(FiMDataError):
        safe_load_pickle(tmp_path)
