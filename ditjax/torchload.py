"""Read PyTorch checkpoints (`torch.save` files) and safetensors files without torch.

`torch.save` files are pickles. Unpickling an untrusted pickle can run arbitrary code, so this reader uses a
restricted unpickler: the only globals it resolves are the few that rebuild tensors and ordered dicts, and any
other global raises `UnsafeCheckpointError` naming it, before anything is called. With `skip_unknown=True` an
unknown global instead becomes an inert placeholder (nothing is imported or called), whose objects are dropped
when flattening and named in a `SkippedObjectsWarning`: a trainer checkpoint's optimizer config may need
omegaconf, its weights do not. Tensors come back as numpy arrays (bfloat16 as `ml_dtypes.bfloat16`), copied out
of their storage so strides and offsets are honoured.

Supported: the zip format of torch >= 1.6 (`<name>/data.pkl` + `<name>/data/<key>`) and the legacy
sequential format (`_use_new_zipfile_serialization=False`).
"""

from __future__ import annotations

import collections
import io
import json
import math
import os
import pickle
import pickletools
import reprlib
import struct
import warnings
import zipfile
import zlib
from typing import Any

import ml_dtypes
import numpy as np

from ditjax.errors import InputError

__all__ = [
    "UnsafeCheckpointError",
    "CheckpointFormatError",
    "SkippedObjectsWarning",
    "load_torch_file",
    "load_safetensors",
    "load_state_dict",
    "flatten_state",
]


class UnsafeCheckpointError(InputError, pickle.UnpicklingError):
    """The checkpoint's pickle asks for a global (class or function) this reader refuses to load."""


class CheckpointFormatError(InputError, ValueError):
    """The file is not a checkpoint this reader understands, or is corrupt."""


class SkippedObjectsWarning(UserWarning):
    """`skip_unknown=True` replaced objects of unknown globals by placeholders; the message names the globals."""


# torch storage class name -> numpy dtype of one element.
_STORAGE_DTYPES = {
    "FloatStorage": np.dtype(np.float32),
    "DoubleStorage": np.dtype(np.float64),
    "HalfStorage": np.dtype(np.float16),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
}

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # torch/serialization.py MAGIC_NUMBER
_LEGACY_PROTOCOL = 1001

# Bounds that no real checkpoint comes near, so that a small crafted file cannot buy unbounded work or memory.
_MAX_PICKLE_BYTES = 1 << 30  # data.pkl holds only the structure, some 100 bytes a tensor
_MAX_DEPTH = 100             # a state dict nests a handful of levels
_MAX_DIMS = 64               # numpy's limit
# All arrays together may hold at most _MAX_EXPANSION times the storage bytes in the file, plus the slack:
# views and expanded (zero-stride) tensors are legal, but a few bytes of pickle must not buy gigabytes.
_MAX_EXPANSION = 16
_EXPANSION_SLACK = 64 << 20


class _PickleError(Exception):
    """Raised inside the unpickler, which does not know the file's name; `_unpickle` re-raises it as
    `kind(f"{path}: {message}")`."""

    def __init__(self, kind: type[InputError], message: str):
        super().__init__(message)
        self.kind = kind


class _NoState:
    """Refuses pickle's BUILD, so a crafted file cannot set attributes on the reader's own objects."""

    def __setstate__(self, state):
        raise _PickleError(UnsafeCheckpointError, f"refusing to set pickled state on {type(self).__name__}")


class _StorageType(_NoState):
    """Stands in for `torch.<X>Storage` inside the pickle: only carries the element dtype."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]

    def __call__(self, *args, **kwargs):
        raise _PickleError(CheckpointFormatError, f"the pickle calls torch.{self.name} directly; a torch.save "
                                                  "file names a storage type only in a tensor's persistent id")


class _Storage(_NoState):
    """One storage: a flat array of `numel` elements, read once the pickle is done."""

    def __init__(self, dtype: np.dtype, numel: int, key: str):
        self.dtype, self.numel, self.key = dtype, numel, key
        self.data: np.ndarray | None = None


class _TensorRef(_NoState):
    """A tensor to be cut out of a storage once all storages are read."""

    def __init__(self, storage: _Storage, offset: int, size: tuple, stride: tuple):
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


class _Skipped:
    """An unknown global under `skip_unknown=True`: creating, calling, filling or setting state on it accepts
    and discards the arguments, so nothing of the file's choosing is imported or run. Each skipped global gets
    a subclass whose `_global` names it."""

    _global = "?"

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        pass

    def __call__(self, *args, **kwargs):
        return self

    # No `self`: pickle also calls these on the class itself (BUILD or APPENDS on a bare global).
    def __setstate__(*args, **kwargs):
        pass

    __setitem__ = append = extend = add = __setstate__

    def __repr__(self):
        return f"<skipped {self._global}>"


def _is_placeholder(obj) -> bool:
    """An object built from a skipped global, or the skipped global itself."""
    return isinstance(obj, _Skipped) or (isinstance(obj, type) and issubclass(obj, _Skipped))


def _bad_arg(value, what: str, expected: str) -> _PickleError:
    """The error for a tensor built from `value`: a refusal if it is a placeholder (a skipped object never
    becomes or feeds a tensor), a format error otherwise."""
    if _is_placeholder(value):
        return _PickleError(UnsafeCheckpointError, f"a tensor's {what} is an object of the skipped global "
                                                   f"'{value._global}'; refusing to build a tensor from it")
    return _PickleError(CheckpointFormatError, f"a tensor's {what} is {type(value).__name__} "
                                               f"{reprlib.repr(value)}, expected {expected}")


def _dims(value, what: str) -> tuple[int, ...]:
    if not isinstance(value, (tuple, list)) or len(value) > _MAX_DIMS:
        raise _bad_arg(value, what, f"a tuple of at most {_MAX_DIMS} ints")
    for v in value:
        if not isinstance(v, int):
            raise _bad_arg(v, f"{what} entry", "an int")
    return tuple(int(v) for v in value)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    # requires_grad, hooks and metadata do not change the values, so only what the values come from is checked.
    if not isinstance(storage, _Storage):
        raise _bad_arg(storage, "storage", "a storage")
    if not isinstance(storage_offset, int):
        raise _bad_arg(storage_offset, "storage offset", "an int")
    return _TensorRef(storage, int(storage_offset), _dims(size, "size"), _dims(stride, "stride"))


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
    if not isinstance(data, _TensorRef):
        raise _bad_arg(data, "data", "a tensor")
    return data  # an nn.Parameter is its tensor for our purposes


class _Rebuild(_NoState):
    """An allow-listed function, wrapped afresh for each `find_class`: pickle's BUILD then reaches only this
    wrapper, which refuses it, never the module's function (a changed `__defaults__` would break every later
    load in the process)."""

    def __init__(self, fn):
        self._fn = fn

    def __call__(self, *args, **kwargs):
        return self._fn(*args, **kwargs)


# The complete allow-list besides torch.<X>Storage: (module, name) -> what it resolves to. Functions are handed
# out as a fresh _Rebuild; OrderedDict is a built-in type, whose attributes BUILD cannot set.
_SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
}


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves only allow-listed globals (or, with `skip_unknown`, placeholders); collects the storages the
    pickle refers to, whose bytes are read after it, and the placeholders it handed out."""

    def __init__(self, file, skip_unknown: bool = False):
        super().__init__(file, encoding="utf-8")
        self.storages: dict[str, _Storage] = {}
        self.skipped: dict[str, type] = {}  # "module.name" -> its placeholder class
        self._skip_unknown = skip_unknown

    def find_class(self, module, name):
        if module == "torch" and name.endswith("Storage"):
            if name in _STORAGE_DTYPES:
                return _StorageType(name)  # a fresh marker each time: nothing shared for a file to tamper with
            raise _PickleError(CheckpointFormatError, f"tensors of storage type torch.{name} are not supported: "
                               "this reader handles float64/32/16, bfloat16, int64/32/16/8, uint8 and bool, "
                               "not complex, float8, quantized or untyped storages")
        safe = _SAFE_GLOBALS.get((module, name))
        if isinstance(safe, type):
            return safe
        if safe is not None:
            return _Rebuild(safe)
        qualified = f"{module}.{name}"
        if self._skip_unknown:
            if qualified not in self.skipped:
                self.skipped[qualified] = type("_Skipped", (_Skipped,), {"_global": qualified})
            return self.skipped[qualified]
        raise _PickleError(UnsafeCheckpointError, (
            f"refusing to load global '{qualified}'; only tensors, parameters and (ordered) dicts/lists of them "
            "can be read without torch. For a training checkpoint whose other objects you do not need, pass "
            "skip_unknown=True; for your own model, re-save `model.state_dict()` (or convert it to "
            ".safetensors) and load that."))

    def persistent_load(self, pid):
        # torch writes ('storage', storage_type, key, location, numel[, view_metadata]).
        if not (isinstance(pid, tuple) and len(pid) in (5, 6) and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[2], str)
                and not _is_placeholder(pid[3]) and isinstance(pid[4], int)):
            raise _PickleError(UnsafeCheckpointError, f"unexpected persistent id {reprlib.repr(pid)}")
        _, storage_type, key, _, numel = pid[:5]
        if numel < 0:
            raise _PickleError(CheckpointFormatError, f"storage {key} has a negative element count {numel}")
        if len(pid) == 6 and pid[5] is not None:
            raise _PickleError(CheckpointFormatError, "storage views (torch < 0.4 files) are not supported")
        if key not in self.storages:
            self.storages[key] = _Storage(storage_type.dtype, int(numel), key)
        return self.storages[key]


# Opcodes that build a tuple from what they pop, and those that pass the top of the stack or a memo entry on.
_TUPLE_OPS = frozenset({"EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3"})
_PUT_OPS = frozenset({"PUT", "BINPUT", "LONG_BINPUT"})
_GET_OPS = frozenset({"GET", "BINGET", "LONG_BINGET"})


def _check_tuple_depth(file, path: str):
    """Refuse a pickle whose tuples nest more than _MAX_DEPTH deep, before the unpickler runs it.

    CPython hashes a tuple by recursing into its items with no recursion limit, so a few megabytes of pickle
    holding a million nested tuples used as a dict key (or as a storage key) overflow the C stack and kill the
    process; no allow-list stops that, as no global is involved. This pass walks the opcodes (nothing is built)
    with a stack of tuple depths. Only tuple-in-tuple nesting counts: a tuple's hash stops at a list or dict
    (unhashable) and a frozenset hashes its items as it is built. Tuples are immutable, so their depth is known
    when they are built, and the memo keeps it. A stream the walk cannot follow is left to the unpickler, which
    fails on it at the same opcode, before running anything after it.
    """
    start = file.tell()
    stack: list[int] = []
    marks: list[int] = []
    memo: dict[int, int] = {}
    try:
        for op, arg, pos in pickletools.genops(file):
            name, before = op.name, op.stack_before
            if pickletools.markobject in before:
                if not marks:
                    return
                cut = marks.pop()
                below = before.index(pickletools.markobject)
                cut -= below
            else:
                below = len(before)
                cut = len(stack) - below
            if cut < 0:
                return
            popped = stack[cut:]
            del stack[cut:]
            if name in _TUPLE_OPS:
                depth = 1 + max(popped, default=0)
                if depth > _MAX_DEPTH:
                    raise CheckpointFormatError(f"{path}: tuples nested more than {_MAX_DEPTH} levels deep "
                                                f"(at byte {pos} of the pickle)")
                stack.append(depth)
            elif name == "MARK":
                marks.append(len(stack))
            elif name in _PUT_OPS:
                if not stack:
                    return
                memo[arg] = stack[-1]
            elif name == "MEMOIZE":
                memo[len(memo)] = popped[-1]
                stack.append(popped[-1])
            elif name in _GET_OPS:
                stack.append(memo.get(arg, 0))
            elif name == "DUP":
                stack.extend(popped * 2)
            else:
                stack.extend(0 for item in op.stack_after if item is not pickletools.markobject)
    except CheckpointFormatError:
        raise
    except (ValueError, EOFError, struct.error):
        return  # not a stream of pickle opcodes: the unpickler says how
    finally:
        file.seek(start)


def _unpickle(file, path: str, skip_unknown: bool = False) -> tuple[Any, _RestrictedUnpickler]:
    """The next pickle in `file`, through the restricted unpickler; any way it is malformed becomes a
    CheckpointFormatError naming the file."""
    _check_tuple_depth(file, path)
    unpickler = _RestrictedUnpickler(file, skip_unknown)
    try:
        return unpickler.load(), unpickler
    except _PickleError as e:
        raise e.kind(f"{path}: {e}") from None
    # Bad opcodes, an allow-listed callable given wrong arguments, a declared length too large to allocate
    # (storages are read after the pickle, so a MemoryError here is always the pickle's own).
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError,
            OverflowError, MemoryError) as e:
        raise CheckpointFormatError(f"{path}: not a readable torch.save pickle "
                                    f"({type(e).__name__}: {str(e):.200})") from None


def _tensor_to_numpy(ref: _TensorRef, path: str, max_bytes: int) -> np.ndarray:
    data = ref.storage.data
    if data is None:
        raise CheckpointFormatError(f"{path}: storage {ref.storage.key} has no data")
    # 2**48 elements bound every size and stride far beyond real tensors, so that no product below overflows numpy.
    if len(ref.size) != len(ref.stride) or not all(0 <= n < 1 << 48 for n in ref.size + ref.stride):
        raise CheckpointFormatError(f"{path}: bad tensor layout size={ref.size} stride={ref.stride}")
    if 0 in ref.size:
        return np.zeros(ref.size, data.dtype)
    # Bounds check before as_strided: a crafted file must not make us read past the storage.
    last = ref.offset + sum((n - 1) * s for n, s in zip(ref.size, ref.stride))
    if ref.offset < 0 or last >= data.size:
        raise CheckpointFormatError(
            f"{path}: tensor view (offset {ref.offset}, size {ref.size}, stride {ref.stride}) reaches element "
            f"{last} of storage {ref.storage.key} which has {data.size}")
    item = data.dtype.itemsize
    if math.prod(ref.size) * item > max_bytes:
        raise CheckpointFormatError(
            f"{path}: tensor of size {ref.size} from the {data.size}-element storage {ref.storage.key} would take "
            f"the arrays past {_MAX_EXPANSION}x the file's storage bytes (+{_EXPANSION_SLACK >> 20} MiB); refusing "
            "expanded (zero-stride) views that inflate a file this implausibly")
    view = np.lib.stride_tricks.as_strided(
        data[ref.offset:], shape=ref.size, strides=tuple(s * item for s in ref.stride), writeable=False)
    return np.array(view, copy=True, order="C")


def _resolve(obj, storages, path: str):
    """Replace every _TensorRef in a nest of dicts/lists/tuples by a numpy array.

    Each object is resolved once (memo by identity): a tensor the pickle refers to many times becomes one array,
    shared containers stay shared, and a cycle or a DAG of lists costs its size, not its number of paths.
    """
    budget = _MAX_EXPANSION * sum(s.data.nbytes for s in storages if s.data is not None) + _EXPANSION_SLACK
    memo: dict[int, Any] = {}

    def visit(node, depth: int):
        nonlocal budget
        if id(node) in memo:
            return memo[id(node)]
        if depth > _MAX_DEPTH:
            raise CheckpointFormatError(f"{path}: containers nested more than {_MAX_DEPTH} levels deep")
        if isinstance(node, _TensorRef):
            out = memo[id(node)] = _tensor_to_numpy(node, path, budget)
            budget -= out.nbytes
        elif isinstance(node, dict):
            out = memo[id(node)] = node.__class__()  # registered before its items, so a cycle ends here
            for k, v in node.items():
                out[k] = visit(v, depth + 1)
        elif isinstance(node, list):
            out = memo[id(node)] = []
            out.extend(visit(v, depth + 1) for v in node)
        elif isinstance(node, tuple):
            out = memo[id(node)] = tuple(visit(v, depth + 1) for v in node)
        elif isinstance(node, (_Storage, _StorageType)):
            raise CheckpointFormatError(f"{path}: bare storages are not supported, save tensors instead")
        else:
            out = node
        return out

    return visit(obj, 0)


def _read_record(zf: zipfile.ZipFile, path: str, name: str, size: int | None = None) -> bytes:
    """The first `size` bytes of zip record `name` (a storage), or all of it (size=None: data.pkl, byteorder).

    Sizes are checked against the zip's directory before anything is read. A storage must be stored
    uncompressed, as torch writes it: a deflated record could inflate a small file into gigabytes.
    """
    try:
        info = zf.getinfo(name)
    except KeyError:
        raise CheckpointFormatError(f"{path}: missing record {name}") from None
    if size is None:
        if info.file_size > _MAX_PICKLE_BYTES:
            raise CheckpointFormatError(f"{path}: record {name} declares {info.file_size} bytes, more than the "
                                        f"{_MAX_PICKLE_BYTES >> 30} GiB this reader accepts for it")
        size = info.file_size
    elif info.compress_type != zipfile.ZIP_STORED:
        raise CheckpointFormatError(
            f"{path}: storage record {name} is compressed (zip method {info.compress_type}); torch.save stores "
            "storages uncompressed, so this file was re-packed or crafted; re-save it with torch")
    elif info.file_size < size:
        raise CheckpointFormatError(f"{path}: storage record {name} has {info.file_size} bytes, fewer than the "
                                    f"{size} its elements need")
    try:
        with zf.open(info) as f:
            raw = f.read(size)
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as e:
        raise CheckpointFormatError(f"{path}: record {name} is damaged ({e}); the file is corrupt or truncated") \
            from None
    if len(raw) != size:
        raise CheckpointFormatError(f"{path}: record {name} is truncated ({len(raw)} of {size} bytes)")
    return raw


def _load_zip(path: str, skip_unknown: bool) -> tuple[Any, _RestrictedUnpickler]:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, EOFError, ValueError, OSError) as e:
        raise CheckpointFormatError(f"{path}: truncated or damaged zip ({e}), e.g. a partial download") from None
    with zf:
        names = zf.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkl) != 1:
            raise CheckpointFormatError(f"{path}: zip file has no single '<name>/data.pkl'; not a torch.save file")
        root = pkl[0][: -len("data.pkl")]
        byteorder = "little"
        if root + "byteorder" in names:
            byteorder = _read_record(zf, path, root + "byteorder").decode(errors="replace").strip()
        if byteorder not in ("little", "big"):
            raise CheckpointFormatError(f"{path}: unknown byteorder {byteorder!r:.40}")
        obj, unpickler = _unpickle(io.BytesIO(_read_record(zf, path, pkl[0])), path, skip_unknown)
        for storage in unpickler.storages.values():
            dtype = storage.dtype.newbyteorder(">" if byteorder == "big" else "<")
            raw = _read_record(zf, path, f"{root}data/{storage.key}", storage.numel * dtype.itemsize)
            storage.data = np.frombuffer(raw, dtype, storage.numel).astype(storage.dtype)
        return obj, unpickler


def _load_legacy(path: str, skip_unknown: bool) -> tuple[Any, _RestrictedUnpickler]:
    with open(path, "rb") as f:
        def header():
            return _unpickle(f, path)[0]

        try:
            magic = header()
        except CheckpointFormatError:
            magic = None
        if magic != _LEGACY_MAGIC:
            raise CheckpointFormatError(f"{path}: not a torch.save file (neither zip nor legacy magic number)")
        if header() != _LEGACY_PROTOCOL:
            raise CheckpointFormatError(f"{path}: unsupported legacy protocol version")
        sys_info = header()
        if isinstance(sys_info, dict) and not sys_info.get("little_endian", True):
            raise CheckpointFormatError(f"{path}: big-endian legacy files are not supported")
        obj, unpickler = _unpickle(f, path, skip_unknown)
        keys = header()
        if not isinstance(keys, list):
            raise CheckpointFormatError(f"{path}: corrupt legacy storage list")
        file_size = os.fstat(f.fileno()).st_size
        for key in keys:
            # Each storage is an int64 element count followed by its raw little-endian bytes.
            storage = unpickler.storages.get(key) if isinstance(key, str) else None
            if storage is None:
                raise CheckpointFormatError(f"{path}: storage {reprlib.repr(key)} listed but never referenced")
            count = f.read(8)
            if len(count) != 8:
                raise CheckpointFormatError(f"{path}: truncated before storage {key}")
            (numel,) = struct.unpack("<q", count)
            if numel != storage.numel:
                raise CheckpointFormatError(f"{path}: storage {key} has {numel} elements in the file but "
                                            f"{storage.numel} in the pickle")
            nbytes, left = numel * storage.dtype.itemsize, file_size - f.tell()
            if nbytes > left:  # checked before reading, so a crafted count allocates nothing
                raise CheckpointFormatError(f"{path}: storage {key} needs {nbytes} bytes but only {left} are "
                                            "left in the file; it is truncated")
            storage.data = np.frombuffer(f.read(nbytes), storage.dtype.newbyteorder("<"), numel) \
                .astype(storage.dtype)
        return obj, unpickler


def _refuse_other_formats(path: str):
    """Name what a file that is not a zip archive is, where that is not a legacy torch.save file either."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head:
        raise CheckpointFormatError(f"{path}: the file is empty")
    if head[257:262] == b"ustar":
        raise CheckpointFormatError(f"{path}: a tar archive, the format of the earliest torch.save versions "
                                    "(before the legacy and zip formats); re-save it with a newer torch")
    if head.startswith(b"PK\x03\x04"):
        raise CheckpointFormatError(f"{path}: truncated or damaged zip, e.g. a partial download (the zip's "
                                    "directory at its end is missing)")


def _few_scalars(node) -> bool:
    """A container of at most 4 scalars, which flattening may meet more than once at little cost."""
    values = node.values() if isinstance(node, dict) else node
    return len(node) <= 4 and all(isinstance(v, (bool, int, float, str, type(None))) for v in values)


def flatten_state(tree, *, sep: str = ".") -> dict[str, np.ndarray]:
    """Flatten nested dicts/lists of arrays into `{"a.b.0.c": array}` (list items keyed by index).

    Python ints/floats/bools become 0-d arrays; strings, None and the placeholders of `skip_unknown=True` are
    dropped (they are metadata such as an optimizer's hyper-parameters, not weights). A state dict is a tree:
    a container reached twice (a cycle, or shared sub-lists whose paths multiply) is refused, except one of a
    few scalars, which Python and pickle share freely (AdamW's default `betas` is one tuple in every param group).
    """
    if not isinstance(tree, (dict, list, tuple)):
        raise CheckpointFormatError(f"expected a dict or list of tensors, got {type(tree).__name__}; "
                                    "use load_torch_file(path, flatten=False) for other objects")
    out: dict[str, np.ndarray] = {}
    seen: set[int] = set()

    def visit(prefix: str, node, depth: int):
        if _is_placeholder(node):
            return
        if isinstance(node, (dict, list, tuple)):
            if depth > _MAX_DEPTH:
                raise CheckpointFormatError(f"'{prefix}': containers nested more than {_MAX_DEPTH} levels deep")
            if not _few_scalars(node):
                if id(node) in seen:
                    raise CheckpointFormatError(f"'{prefix}' is a container already reached under another key "
                                                "(a cycle or a shared sub-container); load with flatten=False")
                seen.add(id(node))
            for k, v in (node.items() if isinstance(node, dict) else enumerate(node)):
                if not _is_placeholder(k):
                    visit(f"{prefix}{sep}{k}" if prefix else str(k), v, depth + 1)
        elif isinstance(node, np.ndarray) or hasattr(node, "__array__"):  # numpy, jax (or CPU torch) arrays
            if prefix in out:
                raise CheckpointFormatError(f"flattening gives key '{prefix}' twice; load with flatten=False")
            out[prefix] = np.asarray(node)
        elif isinstance(node, (bool, int, float)):
            visit(prefix, np.asarray(node), depth)

    visit("", tree, 0)
    return out


def load_torch_file(path, *, flatten: bool = True, skip_unknown: bool = False):
    """Read a `torch.save` file without torch.

    With `flatten=True` (default) returns `dict[str, np.ndarray]` keyed like a state dict, nested containers
    joined by "." (see `flatten_state`); with `flatten=False` returns the saved object itself (dicts, lists,
    numbers, strings) with every tensor replaced by a numpy array.
    Raises UnsafeCheckpointError if the pickle needs anything beyond tensors and containers, unless
    `skip_unknown=True`: then each unknown global becomes an inert placeholder (nothing is imported or called),
    objects built from one are dropped by flattening (kept as placeholders with flatten=False), and a
    SkippedObjectsWarning names the globals; a tensor built from a placeholder is still refused.
    Raises CheckpointFormatError if the file is not a readable torch.save file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    if zipfile.is_zipfile(path):
        obj, unpickler = _load_zip(path, skip_unknown)
    else:
        _refuse_other_formats(path)
        obj, unpickler = _load_legacy(path, skip_unknown)
    obj = _resolve(obj, unpickler.storages.values(), path)
    if unpickler.skipped:
        names = sorted(unpickler.skipped)
        listed = ", ".join(names[:20]) + (f" and {len(names) - 20} more" if len(names) > 20 else "")
        warnings.warn(f"{path}: skip_unknown=True made inert placeholders of the objects of {len(names)} unknown "
                      f"global(s), which flattening drops: {listed}", SkippedObjectsWarning, stacklevel=2)
    if not flatten:
        return obj
    try:
        return flatten_state(obj)
    except CheckpointFormatError as e:
        raise CheckpointFormatError(f"{path}: {e}") from None


_SAFETENSORS_DTYPES = {
    "F64": np.dtype(np.float64), "F32": np.dtype(np.float32), "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16), "I64": np.dtype(np.int64), "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16), "I8": np.dtype(np.int8), "U8": np.dtype(np.uint8), "BOOL": np.dtype(np.bool_),
    "U16": np.dtype(np.uint16), "U32": np.dtype(np.uint32), "U64": np.dtype(np.uint64),
}


def load_safetensors(path) -> dict[str, np.ndarray]:
    """Read a .safetensors file into numpy arrays (bfloat16 included, which `safetensors.numpy` cannot)."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        blob = f.read()
    if len(blob) < 8:
        raise CheckpointFormatError(f"{path}: too short for a safetensors file")
    (n,) = struct.unpack("<Q", blob[:8])
    if 8 + n > len(blob):
        raise CheckpointFormatError(f"{path}: header length {n} runs past the end of the file")
    try:
        header = json.loads(blob[8: 8 + n])
    except (ValueError, RecursionError) as e:
        raise CheckpointFormatError(f"{path}: safetensors header is not JSON ({e})") from None
    if not isinstance(header, dict):
        raise CheckpointFormatError(f"{path}: safetensors header is a JSON {type(header).__name__}, not an object")
    base, out = 8 + n, {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype_name, shape, (start, end) = info["dtype"], info["shape"], info["data_offsets"]
        except (TypeError, KeyError, ValueError):
            raise CheckpointFormatError(f"{path}: tensor {name} has header entry {reprlib.repr(info)}, expected "
                                        "dtype, shape and data_offsets [start, end]") from None
        if not isinstance(dtype_name, str) or dtype_name not in _SAFETENSORS_DTYPES:
            raise CheckpointFormatError(f"{path}: tensor {name} has unsupported dtype {reprlib.repr(dtype_name)}")
        if not (isinstance(shape, list) and all(isinstance(d, int) and d >= 0 for d in shape)
                and isinstance(start, int) and isinstance(end, int)):
            raise CheckpointFormatError(f"{path}: tensor {name} has a malformed shape {reprlib.repr(shape)} or "
                                        f"data_offsets {reprlib.repr(info['data_offsets'])}")
        dtype, numel = _SAFETENSORS_DTYPES[dtype_name], math.prod(shape)
        if not (0 <= start <= end and base + end <= len(blob) and end - start == numel * dtype.itemsize):
            raise CheckpointFormatError(f"{path}: tensor {name} has inconsistent offsets/shape")
        out[name] = np.frombuffer(blob, dtype.newbyteorder("<"), numel, base + start).astype(dtype).reshape(shape)
    return out


def load_state_dict(path_or_obj, *, skip_unknown: bool = False) -> dict[str, np.ndarray]:
    """A flat `{key: np.ndarray}` from a torch.save file, a .safetensors file, or a dict of arrays.

    `skip_unknown` applies to torch.save files (see `load_torch_file`).
    """
    if isinstance(path_or_obj, dict):
        return flatten_state(path_or_obj)
    path = os.fspath(path_or_obj)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    with open(path, "rb") as f:
        head = f.read(16)
    if path.endswith(".safetensors") or (len(head) >= 9 and head[8:9] == b"{" and not zipfile.is_zipfile(path)):
        return load_safetensors(path)
    return load_torch_file(path, skip_unknown=skip_unknown)
