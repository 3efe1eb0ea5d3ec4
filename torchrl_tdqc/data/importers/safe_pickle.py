"""Loading rollout pickles without running the code they may carry.

``pickle.load`` calls whatever callable a file names, so a downloaded rollout can run code
on the reader's machine. :func:`safe_load` reads a pickle with :class:`RestrictedUnpickler`,
which rebuilds only builtin containers and scalars, NumPy arrays and scalars, and torch
tensors, and refuses any other global with an :class:`UnsafePickleError` naming the class and
the file. The refusal happens when the global is looked up, before it is called, so nothing a
refused file asks for runs.

Two rebuild paths are redirected:

- a torch tensor pickled with plain ``pickle`` stores its data through
  ``torch.storage._load_from_bytes``, which calls ``torch.load(..., weights_only=False)`` on
  the inner bytes: here the inner bytes go through ``torch.load(..., weights_only=True)``;
- NumPy arrays of ``ml_dtypes.bfloat16`` (what JAX policies such as pi0 record) are rebuilt
  as ``torch.bfloat16`` tensors from their raw bits, without importing ``ml_dtypes``.
"""
from __future__ import annotations

import _compat_pickle
import builtins
import collections
import io
import os
import pickle
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["UnsafePickleError", "RestrictedUnpickler", "safe_load", "ALLOWED_GLOBALS"]


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle names a global outside :data:`ALLOWED_GLOBALS`; nothing it asked for was run."""


_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001
_STORAGE_DTYPES = {
    f"{name}Storage": dtype
    for name, dtype in (
        ("Float", torch.float32), ("Double", torch.float64), ("Half", torch.float16), ("BFloat16", torch.bfloat16),
        ("Long", torch.int64), ("Int", torch.int32), ("Short", torch.int16), ("Char", torch.int8),
        ("Byte", torch.uint8), ("Bool", torch.bool),
    )
}


class _NotLegacy(Exception):
    pass


class _StorageHeader(pickle.Unpickler):
    """Reads the small header pickles of torch's legacy storage format; knows only storage types."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "torch" and name in _STORAGE_DTYPES:
            return _STORAGE_DTYPES[name]
        raise _NotLegacy(f"{module}.{name}")

    def persistent_load(self, pid: Any) -> Any:
        self.pid = pid
        return pid


def _legacy_storage_view(data: bytes) -> torch.storage.TypedStorage:
    # torch's legacy format (what _load_from_bytes receives): four small pickles (magic number,
    # protocol, system info, the storage's persistent id), the list of keys, then per key an
    # int64 element count and the raw bytes. The storage is a zero-copy view of ``data``.
    f = io.BytesIO(data)
    header = _StorageHeader(f)
    if header.load() != _LEGACY_MAGIC or header.load() != _LEGACY_PROTOCOL:
        raise _NotLegacy("not torch's legacy format")
    info = header.load()
    if not isinstance(info, dict) or not info.get("little_endian", False):
        raise _NotLegacy("not little-endian")
    pid = header.load()
    if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage" and isinstance(pid[1], torch.dtype)):
        raise _NotLegacy("not a single storage")
    dtype, key = pid[1], pid[2]
    if header.load() != [key]:
        raise _NotLegacy("more than one storage")
    numel = int.from_bytes(f.read(8), "little")
    nbytes = numel * torch.empty((), dtype=dtype).element_size()
    offset = f.tell()
    if offset + nbytes > len(data):
        raise pickle.UnpicklingError(f"a torch storage of {nbytes} bytes, {len(data) - offset} left: truncated")
    if nbytes == 0:
        raw = torch.empty(0, dtype=torch.uint8)
    else:
        with warnings.catch_warnings():  # the bytes are only read, never written through the view
            warnings.simplefilter("ignore")
            raw = torch.frombuffer(data, dtype=torch.uint8, count=nbytes, offset=offset)
    return torch.storage.TypedStorage(wrap_storage=raw.untyped_storage(), dtype=dtype, _internal=True)


def _load_storage_from_bytes(data: bytes) -> Any:
    # torch.storage._load_from_bytes without its torch.load(weights_only=False): the legacy
    # layout is parsed here (a view, so a tensor costs its size once, not twice), anything
    # else goes through torch's own restricted unpickler
    try:
        return _legacy_storage_view(data)
    except _NotLegacy:
        return torch.load(io.BytesIO(data), weights_only=True)


class _BFloat16:
    """Stands for ``ml_dtypes.bfloat16``: only ever used as a tag, never instantiated from data."""


class _DTypeProxy:
    """The dtype of a bfloat16 array (its pickled state is ignored: the layout is fixed)."""

    def __setstate__(self, state: Any) -> None:
        pass


def _dtype(obj: Any, align: bool = False, copy: bool = True) -> Any:
    if obj is _BFloat16:
        return _DTypeProxy()
    if not isinstance(obj, str):
        raise UnsafePickleError(f"numpy.dtype({obj!r}): only dtype strings are rebuilt")
    dtype = np.dtype(obj, align=align, copy=copy)
    if dtype.hasobject:
        raise UnsafePickleError(f"numpy dtype {dtype} holds Python objects; refused")
    return dtype


class _ArrayProxy:
    """Collects an ndarray's pickled state; :func:`_resolve` swaps it for the array."""

    value: Any = None

    def __setstate__(self, state: tuple) -> None:
        _, shape, dtype, fortran, raw = state
        if isinstance(dtype, _DTypeProxy):
            order = "F" if fortran else "C"
            bits = np.frombuffer(bytes(raw), dtype="<i2").reshape(shape, order=order)
            self.value = torch.from_numpy(bits.copy(order="C")).view(torch.bfloat16)
            return
        if not isinstance(dtype, np.dtype) or dtype.hasobject:
            raise UnsafePickleError(f"numpy array of dtype {dtype!r}: only numeric arrays are rebuilt")
        array = np.ndarray.__new__(np.ndarray, (0,), "b")
        array.__setstate__(state)
        self.value = array


def _reconstruct(cls: Any, shape: Any, typecode: Any) -> _ArrayProxy:
    if cls is not np.ndarray:
        raise UnsafePickleError(f"numpy array subclass {cls!r}; only numpy.ndarray is rebuilt")
    return _ArrayProxy()


def _frombuffer(buffer: Any, dtype: Any, shape: Any, order: str) -> Any:
    # the protocol-5 form of an ndarray
    proxy = _ArrayProxy()
    proxy.__setstate__((1, tuple(shape), dtype, order == "F", memoryview(buffer).tobytes()))
    return proxy.value


def _scalar(dtype: Any, data: bytes | None = None) -> Any:
    if not isinstance(dtype, np.dtype) or dtype.hasobject or not isinstance(data, bytes):
        raise UnsafePickleError(f"numpy scalar of dtype {dtype!r}: only numeric scalars are rebuilt")
    return np.frombuffer(data, dtype=dtype, count=1)[0]


def _torch_dtypes() -> dict[tuple[str, str], Any]:
    return {("torch", name): getattr(torch, name) for name in dir(torch) if isinstance(getattr(torch, name), torch.dtype)}


#: ``(module, name) -> object`` the unpickler hands out; every other global is refused.
ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    **{("builtins", name): getattr(builtins, name) for name in (
        "set", "frozenset", "bytearray", "complex", "slice", "range", "int", "float", "bool", "str", "bytes",
        "list", "tuple", "dict",
    )},
    ("_codecs", "encode"): __import__("_codecs").encode,  # bytes under pickle protocol 2
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): _dtype,
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy.core.numeric", "_frombuffer"): _frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _frombuffer,
    ("numpy.core.multiarray", "scalar"): _scalar,
    ("numpy._core.multiarray", "scalar"): _scalar,
    ("ml_dtypes", "bfloat16"): _BFloat16,
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): torch._utils._rebuild_tensor,
    ("torch.storage", "_load_from_bytes"): _load_storage_from_bytes,
    ("torch", "Size"): torch.Size,
    **_torch_dtypes(),
}


class RestrictedUnpickler(pickle.Unpickler):
    """A :class:`pickle.Unpickler` that hands out only :data:`ALLOWED_GLOBALS`.

    Args:
        file: a binary file object.

    Keyword Args:
        path (str or PathLike, optional): named in errors.

    Examples:
        >>> import io, pickle, torch
        >>> blob = pickle.dumps({"hidden_states": torch.ones(2, 3), "task_id": 4})
        >>> out = RestrictedUnpickler(io.BytesIO(blob)).load()
        >>> out["hidden_states"].shape, out["task_id"]
        (torch.Size([2, 3]), 4)
    """

    def __init__(self, file: io.BufferedIOBase, *, path: str | os.PathLike | None = None) -> None:
        super().__init__(file)
        self.path = path

    def find_class(self, module: str, name: str) -> Any:
        # protocol 2 writes Python 2 names (__builtin__.set, ...), as pickle's own find_class maps them
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        try:
            return ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            where = f" in {self.path}" if self.path is not None else ""
            raise UnsafePickleError(
                f"refused to load {module}.{name}{where}: a rollout pickle may hold only tensors, numpy "
                "arrays and builtin containers, and this one names another class or function (loading it "
                "with plain pickle would call it). Nothing from the file was run"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"persistent id {pid!r} in {self.path}: not a plain rollout pickle")


def _resolve(obj: Any) -> Any:
    if isinstance(obj, _ArrayProxy):
        if obj.value is None:
            raise UnsafePickleError("a numpy array without its data")
        return obj.value
    if isinstance(obj, dict):
        for key, value in obj.items():
            obj[key] = _resolve(value)
        return obj
    if isinstance(obj, list):
        obj[:] = [_resolve(v) for v in obj]
        return obj
    if isinstance(obj, tuple):
        return tuple(_resolve(v) for v in obj)
    return obj


def safe_load(path: str | os.PathLike) -> Any:
    """Reads a pickle file with :class:`RestrictedUnpickler`.

    Raises:
        UnsafePickleError: the file names a global outside :data:`ALLOWED_GLOBALS` (the
            message names it and the file).
        ValueError: the file is truncated or not a pickle (the message names the file).

    Examples:
        >>> import pickle, tempfile, numpy as np
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = open(f"{d}/r.pkl", "wb").write(pickle.dumps({"probs": np.full((2, 7), 0.5)}))
        ...     safe_load(f"{d}/r.pkl")["probs"].shape
        (2, 7)
    """
    path = Path(path)
    with open(path, "rb") as f:
        try:
            return _resolve(RestrictedUnpickler(f, path=path).load())
        except UnsafePickleError:
            raise
        except (EOFError, pickle.UnpicklingError, ValueError, TypeError, IndexError, KeyError, AttributeError,
                RuntimeError) as err:
            raise ValueError(f"{path}: not a readable pickle (truncated or corrupt?): {type(err).__name__}: {err}") from None
