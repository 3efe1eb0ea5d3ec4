"""Loading rollout pickles without running the code they may carry.

``pickle.load`` calls whatever callable a file names, so a downloaded rollout can run code
on the reader's machine. :func:`safe_load` reads a pickle with :class:`RestrictedUnpickler`,
which rebuilds only builtin containers and scalars, NumPy arrays and scalars, and torch
tensors, and refuses any other global with an :class:`UnsafePickleError` naming the class and
the file. The refusal happens when the global is looked up, before it is called, so nothing a
refused file asks for runs.

Sizes are bounded before anything is allocated: a tensor, array, ``bytes`` or container whose
declared size exceeds what the file can hold (its byte count) or the ``max_bytes`` cap is an
:class:`UnsafePickleError` naming the file and the sizes. A few bytes of pickle can otherwise
declare gigabytes: ``bytes(3_000_000_000)``, ``set(range(10**10))``, a stride-0 tensor of shape
``[T, 7, 2e9]`` over one element (which every later step would materialise), a deflated zip
archive inside a storage. The tensors and arrays of the whole file are bounded the same way,
counting each reference (a list of 100 000 references to one tensor is what stacking it
allocates).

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
import math
import os
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["UnsafePickleError", "RestrictedUnpickler", "safe_load", "ALLOWED_GLOBALS", "check_zip_sizes"]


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


class _Limit:
    """The most bytes one object of a file may declare, and the file that errors name.

    Each object the unpickler builds is checked against it before any memory is given to it.
    """

    def __init__(self, *, path: str | os.PathLike | None, file_bytes: int | None, max_bytes: int | None) -> None:
        self.path = path
        bounds = [(file_bytes, f"the file holds ({file_bytes} bytes)"), (max_bytes, f"the cap max_bytes={max_bytes}")]
        bounds = [(n, why) for n, why in bounds if n is not None]
        self.bytes, self.why = min(bounds) if bounds else (math.inf, "")

    def check(self, nbytes: int, what: str) -> None:
        if nbytes > self.bytes:
            where = f" in {self.path}" if self.path is not None else ""
            raise UnsafePickleError(
                f"{what}{where} declares {nbytes} bytes, more than {self.why}; refused before allocating it (a "
                "pickle bomb or a damaged file)"
            )


def _nbytes(shape: Any, itemsize: int, limit: _Limit, what: str) -> int:
    if isinstance(shape, int):
        shape = (shape,)
    if not isinstance(shape, (tuple, list, torch.Size)) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        where = f" in {limit.path}" if limit.path is not None else ""
        raise UnsafePickleError(f"{what}{where} has shape {shape!r}; expected non-negative integers")
    return math.prod(shape) * itemsize


def _declared_length(fn: Any, arg: Any) -> int | None:
    # what a builtin call would build from its first argument: bytes(n) / bytearray(n) n bytes,
    # a range as many items as it counts (a few bytes of pickle can name range(10**10));
    # anything else was already read from the file, so the file bounds it
    if fn in (bytes, bytearray) and isinstance(arg, int) and not isinstance(arg, bool):
        return arg
    if isinstance(arg, range):
        try:
            return len(arg)
        except OverflowError:
            return 1 << 64
    return None


def _bounded_builtin(fn: Any, limit: _Limit) -> Any:
    def call(*args: Any, **kwargs: Any) -> Any:
        n = _declared_length(fn, args[0]) if args else None
        if n is not None:
            limit.check(n, f"{fn.__name__}() of {n} items")
        return fn(*args, **kwargs)

    return call


def _bounded_rebuild(fn: Any, limit: _Limit) -> Any:
    # a tensor's shape may reach far past its storage through zero strides (no memory until
    # something reads it whole, which every importer does): bound the shape, not the storage
    def rebuild(storage: Any, storage_offset: Any, size: Any, stride: Any, *args: Any, **kwargs: Any) -> Any:
        itemsize = getattr(getattr(storage, "dtype", None), "itemsize", 1)
        limit.check(_nbytes(size, itemsize, limit, f"a tensor of shape {size!r}"), f"a tensor of shape {tuple(size)}")
        return fn(storage, storage_offset, size, stride, *args, **kwargs)

    return rebuild


def _bounded_ndarray(limit: _Limit) -> Any:
    # numpy.ndarray is allowed as _reconstruct's class argument; called directly it allocates
    # the shape it is given
    def ndarray(shape: Any, dtype: Any = float, *args: Any, **kwargs: Any) -> np.ndarray:
        itemsize = np.dtype(dtype).itemsize if isinstance(dtype, (np.dtype, type, str)) else 1
        limit.check(_nbytes(shape, itemsize, limit, "numpy.ndarray()"), f"numpy.ndarray({shape!r})")
        return np.ndarray(shape, dtype, *args, **kwargs)

    ndarray.__wrapped__ = np.ndarray
    return ndarray


def check_zip_sizes(file: str | os.PathLike | io.BytesIO, *, limit_bytes: int | float, what: str) -> None:
    """Refuses a zip archive (torch's checkpoint format) whose members declare more bytes than ``limit_bytes``.

    torch reads deflated members too, so a small archive can declare gigabytes; the declared
    (uncompressed) sizes are read from the archive's directory, before any member is read.

    Raises:
        UnsafePickleError: naming ``what``, the declared total and the limit.
        ValueError: not a readable zip archive.
    """
    try:
        with zipfile.ZipFile(file) as archive:
            declared = sum(info.file_size for info in archive.infolist())
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        raise ValueError(f"{what}: not a readable zip archive (truncated or damaged?): {err}") from None
    if declared > limit_bytes:
        raise UnsafePickleError(f"{what}: its members declare {declared} bytes, more than {limit_bytes} (the file's "
                                "size or the cap); refused before reading them (a zip bomb or a damaged file)")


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


def _load_storage_from_bytes(data: bytes, limit: _Limit | None = None) -> Any:
    # torch.storage._load_from_bytes without its torch.load(weights_only=False): the legacy
    # layout is parsed here (a view, so a tensor costs its size once, not twice); a zip archive
    # goes through torch's own restricted unpickler once its declared sizes are bounded. Other
    # legacy variants are refused: torch allocates the storage sizes they declare before reading
    limit = limit or _Limit(path=None, file_bytes=None, max_bytes=None)
    if not isinstance(data, (bytes, bytearray)):
        raise UnsafePickleError(f"a torch storage from a {type(data).__name__}; expected bytes")
    if not data.startswith(b"PK\x03\x04"):  # not a zip archive: torch's legacy layout
        try:
            return _legacy_storage_view(data)
        except _NotLegacy as why:
            where = f" in {limit.path}" if limit.path is not None else ""
            raise UnsafePickleError(f"a torch storage{where} in a layout this reader does not bound ({why}); "
                                    "refused") from None
    check_zip_sizes(io.BytesIO(data), limit_bytes=min(len(data), limit.bytes),
                    what=f"a torch storage in {limit.path}" if limit.path is not None else "a torch storage")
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
    limit: _Limit | None = None

    def __setstate__(self, state: tuple) -> None:
        _, shape, dtype, fortran, raw = state
        if self.limit is not None:
            itemsize = 2 if isinstance(dtype, _DTypeProxy) else getattr(dtype, "itemsize", 1)
            self.limit.check(_nbytes(shape, itemsize, self.limit, "a numpy array"), f"a numpy array of shape {shape}")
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


def _reconstruct(cls: Any, shape: Any, typecode: Any, limit: _Limit | None = None) -> _ArrayProxy:
    if getattr(cls, "__wrapped__", cls) is not np.ndarray:
        raise UnsafePickleError(f"numpy array subclass {cls!r}; only numpy.ndarray is rebuilt")
    proxy = _ArrayProxy()
    proxy.limit = limit
    return proxy


def _frombuffer(buffer: Any, dtype: Any, shape: Any, order: str, limit: _Limit | None = None) -> Any:
    # the protocol-5 form of an ndarray
    proxy = _ArrayProxy()
    proxy.limit = limit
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


_SIZED_BUILTINS = (set, frozenset, list, tuple, dict, bytes, bytearray)


class RestrictedUnpickler(pickle.Unpickler):
    """A :class:`pickle.Unpickler` that hands out only :data:`ALLOWED_GLOBALS`, with bounded sizes.

    Every tensor, array, ``bytes`` and container built from a ``range`` is checked, before it
    is allocated, against the smaller of the file's size (when the file reports it) and
    ``max_bytes``; a larger one is an :class:`UnsafePickleError`.

    Args:
        file: a binary file object.

    Keyword Args:
        path (str or PathLike, optional): named in errors.
        max_bytes (int, optional): the most bytes one object may declare, on top of the file's
            own size.

    Examples:
        >>> import io, pickle, torch
        >>> blob = pickle.dumps({"hidden_states": torch.ones(2, 3), "task_id": 4})
        >>> out = RestrictedUnpickler(io.BytesIO(blob)).load()
        >>> out["hidden_states"].shape, out["task_id"]
        (torch.Size([2, 3]), 4)
    """

    def __init__(self, file: io.BufferedIOBase, *, path: str | os.PathLike | None = None,
                 max_bytes: int | None = None) -> None:
        super().__init__(file)
        if max_bytes is not None and (isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0):
            raise ValueError(f"RestrictedUnpickler: max_bytes={max_bytes!r}; expected a non-negative int or None")
        self.path = path
        self.limit = limit = _Limit(path=path, file_bytes=_file_bytes(file), max_bytes=max_bytes)
        self._bounded: dict[int, Any] = {id(fn): _bounded_builtin(fn, limit) for fn in _SIZED_BUILTINS}
        self._bounded.update({
            id(fn): _bounded_rebuild(fn, limit) for fn in (torch._utils._rebuild_tensor_v2, torch._utils._rebuild_tensor)
        })
        self._bounded[id(np.ndarray)] = _bounded_ndarray(limit)
        self._bounded.update({
            id(fn): (lambda fn: lambda *args: fn(*args, limit=limit))(fn)
            for fn in (_load_storage_from_bytes, _reconstruct, _frombuffer)
        })

    def find_class(self, module: str, name: str) -> Any:
        # protocol 2 writes Python 2 names (__builtin__.set, ...), as pickle's own find_class maps them
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        try:
            found = ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            where = f" in {self.path}" if self.path is not None else ""
            raise UnsafePickleError(
                f"refused to load {module}.{name}{where}: a rollout pickle may hold only tensors, numpy "
                "arrays and builtin containers, and this one names another class or function (loading it "
                "with plain pickle would call it). Nothing from the file was run"
            ) from None
        return self._bounded.get(id(found), found)

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"persistent id {pid!r} in {self.path}: not a plain rollout pickle")


def _file_bytes(file: Any) -> int | None:
    """The byte count of an open file (or an in-memory buffer); ``None`` if it does not say."""
    try:
        return os.fstat(file.fileno()).st_size
    except (AttributeError, OSError, io.UnsupportedOperation):
        pass
    if isinstance(file, io.BytesIO):
        return len(file.getbuffer())
    return None


def _resolve(obj: Any, seen: dict[int, tuple[Any, Any, int]] | None = None) -> tuple[Any, int]:
    """``(obj with arrays in place of their proxies, bytes of its tensors and arrays)``.

    The bytes count every reference (what stacking a list of them allocates). Each container
    is walked once: a few hundred bytes of memo references can nest one list in itself
    2 ** 40 times over, which a walk of every path never ends. ``seen`` keeps each original
    alive beside its result, so no id is reused during the walk.
    """
    seen = {} if seen is None else seen
    if id(obj) in seen:
        return seen[id(obj)][1:]
    if isinstance(obj, _ArrayProxy):
        if obj.value is None:
            raise UnsafePickleError("a numpy array without its data")
        seen[id(obj)] = (obj, obj.value, obj.value.nbytes if isinstance(obj.value, np.ndarray) else
                         obj.value.numel() * obj.value.element_size())
    elif isinstance(obj, (torch.Tensor, np.ndarray)):
        return obj, obj.numel() * obj.element_size() if isinstance(obj, torch.Tensor) else obj.nbytes
    elif isinstance(obj, dict):
        seen[id(obj)] = (obj, obj, 0)  # a cycle counts once
        total = 0
        for key, value in obj.items():
            obj[key], nbytes = _resolve(value, seen)
            total += nbytes
        seen[id(obj)] = (obj, obj, total)
    elif isinstance(obj, (list, tuple)):
        seen[id(obj)] = (obj, obj, 0)
        parts = [_resolve(v, seen) for v in obj]
        total = sum(nbytes for _, nbytes in parts)
        if isinstance(obj, list):
            obj[:] = [value for value, _ in parts]
            seen[id(obj)] = (obj, obj, total)
        else:
            seen[id(obj)] = (obj, tuple(value for value, _ in parts), total)
    else:
        return obj, 0
    return seen[id(obj)][1:]


def _resolve_bounded(obj: Any, limit: _Limit) -> Any:
    value, nbytes = _resolve(obj)
    limit.check(nbytes, "its tensors and arrays (each reference counted, as stacking them would)")
    return value


def safe_load(path: str | os.PathLike, *, max_bytes: int | None = None) -> Any:
    """Reads a pickle file with :class:`RestrictedUnpickler`.

    Keyword Args:
        max_bytes (int, optional): the most bytes one tensor, array or ``bytes`` may declare;
            the file's own size bounds them in any case.

    Raises:
        UnsafePickleError: the file names a global outside :data:`ALLOWED_GLOBALS`, or an
            object declaring more bytes than the file holds or ``max_bytes`` (the message
            names it and the file).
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
            unpickler = RestrictedUnpickler(f, path=path, max_bytes=max_bytes)
            return _resolve_bounded(unpickler.load(), unpickler.limit)
        except UnsafePickleError:
            raise
        except (EOFError, pickle.UnpicklingError, ValueError, TypeError, IndexError, KeyError, AttributeError,
                RuntimeError, OverflowError, MemoryError) as err:
            raise ValueError(f"{path}: not a readable pickle (truncated or corrupt?): {type(err).__name__}: {err}") from None
