"""Read PyTorch checkpoints (`torch.save` files) and safetensors files without torch.

`torch.save` files are pickles. Unpickling an untrusted pickle can run arbitrary code, so this reader uses a
restricted unpickler: the only globals it resolves are the few that rebuild tensors and ordered dicts, and any
other global raises `UnsafeCheckpointError` naming it, before anything is called. Tensors come back as numpy
arrays (bfloat16 as `ml_dtypes.bfloat16`), copied out of their storage so strides and offsets are honoured.

Supported: the zip format of torch >= 1.6 (`<name>/data.pkl` + `<name>/data/<key>`) and the legacy
sequential format (`_use_new_zipfile_serialization=False`).
"""

from __future__ import annotations

import collections
import io
import json
import os
import pickle
import struct
import zipfile
from typing import Any

import ml_dtypes
import numpy as np

from ditjax.errors import InputError

__all__ = [
    "UnsafeCheckpointError",
    "CheckpointFormatError",
    "load_torch_file",
    "load_safetensors",
    "load_state_dict",
    "flatten_state",
]


class UnsafeCheckpointError(InputError, pickle.UnpicklingError):
    """The checkpoint's pickle asks for a global (class or function) this reader refuses to load."""


class CheckpointFormatError(InputError, ValueError):
    """The file is not a checkpoint this reader understands, or is corrupt."""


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


class _NoState:
    """Refuses pickle's BUILD, so a crafted file cannot set attributes on the reader's own objects."""

    def __setstate__(self, state):
        raise UnsafeCheckpointError(f"refusing to set pickled state on {type(self).__name__}")


class _StorageType(_NoState):
    """Stands in for `torch.<X>Storage` inside the pickle: only carries the element dtype."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]


class _Storage(_NoState):
    """One storage: a flat array of `numel` elements, filled now (zip) or later (legacy format)."""

    def __init__(self, dtype: np.dtype, numel: int, key: str):
        self.dtype, self.numel, self.key = dtype, numel, key
        self.data: np.ndarray | None = None


class _TensorRef(_NoState):
    """A tensor to be cut out of a storage once all storages are read."""

    def __init__(self, storage: _Storage, offset: int, size: tuple, stride: tuple):
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    if not isinstance(storage, _Storage):
        raise CheckpointFormatError(f"tensor rebuild got {type(storage).__name__}, expected a storage")
    return _TensorRef(storage, int(storage_offset), tuple(int(s) for s in size), tuple(int(s) for s in stride))


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
    return data  # an nn.Parameter is its tensor for our purposes


# The complete allow-list besides torch.<X>Storage: (module, name) -> what it resolves to.
_SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, path: str, storages: dict[str, _Storage], read_storage=None):
        super().__init__(file, encoding="utf-8")
        self._path, self._storages, self._read_storage = path, storages, read_storage

    def find_class(self, module, name):
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)  # a fresh marker each time: nothing shared for a file to tamper with
        try:
            return _SAFE_GLOBALS[(module, name)]
        except KeyError:
            raise UnsafeCheckpointError(
                f"{self._path}: refusing to load global '{module}.{name}'; only tensors, parameters and "
                "(ordered) dicts/lists of them can be read without torch. If this is your own checkpoint, "
                "re-save `model.state_dict()` (or convert it to .safetensors) and load that."
            ) from None

    def persistent_load(self, pid):
        # torch writes ('storage', storage_type, key, location, numel[, view_metadata]).
        if not (isinstance(pid, tuple) and len(pid) in (5, 6) and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[4], int)):
            raise UnsafeCheckpointError(f"{self._path}: unexpected persistent id {pid!r:.200}")
        if len(pid) == 6 and pid[5] is not None:
            raise CheckpointFormatError(f"{self._path}: storage views (torch < 0.4 files) are not supported")
        key = str(pid[2])
        if key not in self._storages:
            storage = _Storage(pid[1].dtype, pid[4], key)
            if self._read_storage is not None:
                storage.data = self._read_storage(storage)
            self._storages[key] = storage
        return self._storages[key]


def _tensor_to_numpy(ref: _TensorRef, path: str) -> np.ndarray:
    data = ref.storage.data
    if data is None:
        raise CheckpointFormatError(f"{path}: storage {ref.storage.key} has no data")
    if any(s < 0 for s in ref.size) or any(s < 0 for s in ref.stride) or len(ref.size) != len(ref.stride):
        raise CheckpointFormatError(f"{path}: bad tensor layout size={ref.size} stride={ref.stride}")
    if 0 in ref.size:
        return np.zeros(ref.size, data.dtype)
    # Bounds check before as_strided: a crafted file must not make us read past the storage.
    last = ref.offset + sum((n - 1) * s for n, s in zip(ref.size, ref.stride))
    if ref.offset < 0 or last >= data.size:
        raise CheckpointFormatError(
            f"{path}: tensor view (offset {ref.offset}, size {ref.size}, stride {ref.stride}) reaches element "
            f"{last} of storage {ref.storage.key} which has {data.size}")
    n_out = int(np.prod(ref.size, dtype=object))
    if n_out > 16 * data.size + 2**24:
        # Zero strides (expanded views) are legal, but a crafted file could ask for a petabyte from 4 bytes.
        raise CheckpointFormatError(f"{path}: tensor of size {ref.size} from a {data.size}-element storage "
                                    "expands it implausibly; refusing")
    item = data.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        data[ref.offset:], shape=ref.size, strides=tuple(s * item for s in ref.stride), writeable=False)
    return np.array(view, copy=True, order="C")


def _resolve(obj, path: str):
    """Replace every _TensorRef in a nest of dicts/lists/tuples by a numpy array."""
    if isinstance(obj, _TensorRef):
        return _tensor_to_numpy(obj, path)
    if isinstance(obj, dict):
        out = obj.__class__()
        for k, v in obj.items():
            out[k] = _resolve(v, path)
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(_resolve(v, path) for v in obj)
    if isinstance(obj, (_Storage, _StorageType)):
        raise CheckpointFormatError(f"{path}: bare storages are not supported, save tensors instead")
    return obj


def _load_zip(path: str) -> Any:
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkl) != 1:
            raise CheckpointFormatError(f"{path}: zip file has no single '<name>/data.pkl'; not a torch.save file")
        root = pkl[0][: -len("data.pkl")]
        byteorder = "little"
        if root + "byteorder" in names:
            byteorder = zf.read(root + "byteorder").decode().strip()
        if byteorder not in ("little", "big"):
            raise CheckpointFormatError(f"{path}: unknown byteorder {byteorder!r}")

        def read_storage(storage: _Storage) -> np.ndarray:
            name = f"{root}data/{storage.key}"
            try:
                raw = zf.read(name)
            except KeyError:
                raise CheckpointFormatError(f"{path}: missing storage record {name}") from None
            dtype = storage.dtype.newbyteorder(">" if byteorder == "big" else "<")
            if len(raw) < storage.numel * dtype.itemsize:
                raise CheckpointFormatError(f"{path}: storage {name} is shorter than its {storage.numel} elements")
            return np.frombuffer(raw, dtype, storage.numel).astype(storage.dtype)

        unpickler = _RestrictedUnpickler(io.BytesIO(zf.read(pkl[0])), path, {}, read_storage)
        return _resolve(unpickler.load(), path)


def _load_legacy(path: str) -> Any:
    with open(path, "rb") as f:
        def header():
            return _RestrictedUnpickler(f, path, {}).load()

        if header() != _LEGACY_MAGIC:
            raise CheckpointFormatError(f"{path}: not a torch.save file (neither zip nor legacy magic number)")
        if header() != _LEGACY_PROTOCOL:
            raise CheckpointFormatError(f"{path}: unsupported legacy protocol version")
        sys_info = header()
        if isinstance(sys_info, dict) and not sys_info.get("little_endian", True):
            raise CheckpointFormatError(f"{path}: big-endian legacy files are not supported")
        storages: dict[str, _Storage] = {}
        obj = _RestrictedUnpickler(f, path, storages).load()
        keys = header()
        if not isinstance(keys, list):
            raise CheckpointFormatError(f"{path}: corrupt legacy storage list")
        for key in keys:
            # Each storage is an int64 element count followed by its raw little-endian bytes.
            if str(key) not in storages:
                raise CheckpointFormatError(f"{path}: storage {key} listed but never referenced")
            storage = storages[str(key)]
            (numel,) = struct.unpack("<q", f.read(8))
            raw = f.read(numel * storage.dtype.itemsize)
            if numel != storage.numel or len(raw) != numel * storage.dtype.itemsize:
                raise CheckpointFormatError(f"{path}: storage {key} is truncated or has the wrong size")
            storage.data = np.frombuffer(raw, storage.dtype.newbyteorder("<")).astype(storage.dtype)
        return _resolve(obj, path)


def flatten_state(tree, *, sep: str = ".") -> dict[str, np.ndarray]:
    """Flatten nested dicts/lists of arrays into `{"a.b.0.c": array}` (list items keyed by index).

    Python ints/floats/bools become 0-d arrays; strings and None are dropped (they are metadata such as an
    optimizer's hyper-parameters, not weights).
    """
    if not isinstance(tree, (dict, list, tuple)):
        raise CheckpointFormatError(f"expected a dict or list of tensors, got {type(tree).__name__}; "
                                    "use load_torch_file(path, flatten=False) for other objects")
    out: dict[str, np.ndarray] = {}

    def visit(prefix: str, node):
        if isinstance(node, dict):
            items = node.items()
        elif isinstance(node, (list, tuple)):
            items = enumerate(node)
        elif isinstance(node, np.ndarray) or hasattr(node, "__array__"):  # numpy, jax (or CPU torch) arrays
            if prefix in out:
                raise CheckpointFormatError(f"flattening gives key '{prefix}' twice; load with flatten=False")
            out[prefix] = np.asarray(node)
            return
        elif isinstance(node, (bool, int, float)):
            return visit(prefix, np.asarray(node))
        else:
            return
        for k, v in items:
            visit(f"{prefix}{sep}{k}" if prefix else str(k), v)

    visit("", tree)
    return out


def load_torch_file(path, *, flatten: bool = True):
    """Read a `torch.save` file without torch.

    With `flatten=True` (default) returns `dict[str, np.ndarray]` keyed like a state dict, nested containers
    joined by "." (see `flatten_state`); with `flatten=False` returns the saved object itself (dicts, lists,
    numbers, strings) with every tensor replaced by a numpy array.
    Raises UnsafeCheckpointError if the pickle needs anything beyond tensors and containers.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    obj = _load_zip(path) if zipfile.is_zipfile(path) else _load_legacy(path)
    return flatten_state(obj) if flatten else obj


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
    except ValueError as e:
        raise CheckpointFormatError(f"{path}: safetensors header is not JSON ({e})") from None
    base, out = 8 + n, {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if info["dtype"] not in _SAFETENSORS_DTYPES:
            raise CheckpointFormatError(f"{path}: tensor {name} has unsupported dtype {info['dtype']}")
        dtype = _SAFETENSORS_DTYPES[info["dtype"]]
        shape = tuple(info["shape"])
        start, end = info["data_offsets"]
        if not (0 <= start <= end and base + end <= len(blob)
                and end - start == int(np.prod(shape, dtype=np.int64)) * dtype.itemsize):
            raise CheckpointFormatError(f"{path}: tensor {name} has inconsistent offsets/shape")
        out[name] = np.frombuffer(blob, dtype.newbyteorder("<"), int(np.prod(shape)), base + start) \
            .astype(dtype).reshape(shape)
    return out


def load_state_dict(path_or_obj) -> dict[str, np.ndarray]:
    """A flat `{key: np.ndarray}` from a torch.save file, a .safetensors file, or a dict of arrays."""
    if isinstance(path_or_obj, dict):
        return flatten_state(path_or_obj)
    path = os.fspath(path_or_obj)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    with open(path, "rb") as f:
        head = f.read(16)
    if path.endswith(".safetensors") or (len(head) >= 9 and head[8:9] == b"{" and not zipfile.is_zipfile(path)):
        return load_safetensors(path)
    return load_torch_file(path)
