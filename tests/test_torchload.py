"""Torch-free checkpoint reader: real torch.save fixtures, safetensors, and refusal of malicious pickles."""

import json
import os
import pickle
import struct
import zipfile

import ml_dtypes
import numpy as np
import pytest

from ditjax import torchload
from ditjax.torchload import CheckpointFormatError, UnsafeCheckpointError

FIXTURES = os.path.join(os.path.dirname(__file__), "fixtures")


@pytest.fixture(scope="module")
def expected():
    with np.load(os.path.join(FIXTURES, "torch_state_expected.npz"), allow_pickle=False) as z:
        values = dict(z)
    with open(os.path.join(FIXTURES, "torch_state_expected.json")) as f:
        meta = json.load(f)
    return values, meta


@pytest.mark.parametrize("name", ["torch_state.pt", "torch_state_legacy.pt"])
def test_reads_real_torch_file(name, expected):
    values, meta = expected
    got = torchload.load_torch_file(os.path.join(FIXTURES, name))
    assert set(got) == set(values) | {"step"}
    for key, want in values.items():
        dtype = np.dtype(ml_dtypes.bfloat16) if meta["dtypes"][key] == "bfloat16" else np.dtype(meta["dtypes"][key])
        assert got[key].dtype == dtype, key
        assert got[key].shape == want.shape, key
        np.testing.assert_array_equal(got[key].astype(want.dtype), want, err_msg=key)
        assert got[key].flags.c_contiguous and got[key].flags.owndata, key
    assert int(got["step"]) == meta["step"]
    # The views were saved sharing `base`'s storage; their values must be the view, not the storage prefix.
    np.testing.assert_array_equal(got["transposed"], got["base"].T)
    np.testing.assert_array_equal(got["strided_slice"], got["base"][1:, ::2])


def test_unflattened_keeps_structure():
    obj = torchload.load_torch_file(os.path.join(FIXTURES, "torch_state.pt"), flatten=False)
    assert isinstance(obj["blocks"], list) and list(obj["blocks"][0]) == ["proj", "scale"]
    assert list(obj["blocks"][0]["proj"]) == ["weight", "bias"]
    assert obj["step"] == 7 and isinstance(obj["base"], np.ndarray)


def _zip_with_pickle(path, payload: bytes):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", payload)
        zf.writestr("archive/byteorder", "little")


class _CallsSystem:
    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


@pytest.mark.parametrize("layout", ["zip", "legacy", "nested"])
def test_malicious_pickle_is_refused_without_running(tmp_path, layout):
    sentinel = tmp_path / "pwned"
    evil = _CallsSystem(f"touch {sentinel}")
    path = tmp_path / "evil.pt"
    if layout == "zip":
        _zip_with_pickle(path, pickle.dumps(evil, protocol=2))
    elif layout == "nested":  # hidden deep inside an otherwise ordinary state dict
        _zip_with_pickle(path, pickle.dumps({"model": {"w": [1, 2, {"x": evil}]}}, protocol=2))
    else:
        with open(path, "wb") as f:
            for header in (torchload._LEGACY_MAGIC, torchload._LEGACY_PROTOCOL, {"little_endian": True}):
                pickle.dump(header, f, protocol=2)
            pickle.dump(evil, f, protocol=2)
    with pytest.raises(UnsafeCheckpointError, match=r"(os|posix)\.system"):
        torchload.load_torch_file(path)
    with pytest.raises(UnsafeCheckpointError):
        torchload.load_state_dict(path)
    assert not sentinel.exists()


@pytest.mark.parametrize("module,name", [("builtins", "eval"), ("torch", "load"), ("torch._utils", "_rebuild_qtensor"),
                                         ("collections", "defaultdict"), ("numpy.core.multiarray", "_reconstruct")])
def test_refuses_every_other_global(tmp_path, module, name):
    path = tmp_path / "g.pt"
    _zip_with_pickle(path, b"\x80\x02c" + f"{module}\n{name}\n".encode() + b")R.")
    with pytest.raises(UnsafeCheckpointError, match=f"{module}.{name}"):
        torchload.load_torch_file(path)


def _str(s: str) -> bytes:
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _int(n: int) -> bytes:
    return b"J" + struct.pack("<i", n)


def _handmade_tensor_pickle(numel, offset, size, stride) -> bytes:
    """Opcodes torch would write for one float tensor: _rebuild_tensor_v2(storage, offset, size, stride, ...)."""
    tup = lambda xs: b"(" + b"".join(_int(x) for x in xs) + b"t"
    storage = b"(" + _str("storage") + b"ctorch\nFloatStorage\n" + _str("0") + _str("cpu") + _int(numel) + b"tQ"
    return (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(" + storage + _int(offset) + tup(size) + tup(stride)
            + b"\x89ccollections\nOrderedDict\n)Rt" + b"R.")


def test_handmade_view_and_out_of_bounds_view(tmp_path):
    data = np.arange(10, dtype="<f4").tobytes()
    ok, bad = tmp_path / "ok.pt", tmp_path / "bad.pt"
    for path, args in [(ok, (10, 1, (3, 2), (3, 1))), (bad, (10, 2, (3, 4), (3, 1)))]:
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("x/data.pkl", _handmade_tensor_pickle(*args))
            zf.writestr("x/data/0", data)
    # offset 1, rows start every 3 elements: [[1, 2], [4, 5], [7, 8]]
    np.testing.assert_array_equal(torchload.load_torch_file(ok, flatten=False),
                                  np.array([[1, 2], [4, 5], [7, 8]], np.float32))
    # offset 2 + (3-1)*3 + (4-1)*1 = 11 is past the 10-element storage: must not read out of bounds.
    with pytest.raises(CheckpointFormatError, match="reaches element 11"):
        torchload.load_torch_file(bad)
    # zero strides are bounds-safe but must not expand 10 elements into 10**12
    huge = tmp_path / "huge.pt"
    with zipfile.ZipFile(huge, "w") as zf:
        zf.writestr("x/data.pkl", _handmade_tensor_pickle(10, 0, (10**6, 10**6), (0, 0)))
        zf.writestr("x/data/0", data)
    with pytest.raises(CheckpointFormatError, match="implausibly"):
        torchload.load_torch_file(huge, flatten=False)
    with pytest.raises(CheckpointFormatError, match="flatten=False"):
        torchload.load_torch_file(ok)  # a bare tensor has no keys to flatten into


def test_not_a_checkpoint(tmp_path):
    path = tmp_path / "junk.pt"
    path.write_bytes(b"\x80\x02K\x05.")  # a valid pickle of the int 5, but not torch's magic number
    with pytest.raises(CheckpointFormatError, match="not a torch.save file"):
        torchload.load_torch_file(path)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        torchload.load_torch_file(tmp_path / "missing.pt")


def _write_safetensors(path, tensors: dict[str, tuple[str, np.ndarray]]):
    header, blobs, pos = {"__metadata__": {"format": "np"}}, [], 0
    for name, (dtype, arr) in tensors.items():
        raw = np.ascontiguousarray(arr).tobytes()
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [pos, pos + len(raw)]}
        blobs.append(raw)
        pos += len(raw)
    head = json.dumps(header).encode()
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(head)) + head + b"".join(blobs))


def test_safetensors_and_dict_inputs(tmp_path):
    from safetensors.numpy import save_file

    rng = np.random.default_rng(0)
    w = rng.standard_normal((3, 4)).astype(np.float32)
    idx = np.array([5, -7], np.int64)
    path = tmp_path / "m.safetensors"
    save_file({"layer.w": w, "idx": idx}, str(path))
    got = torchload.load_state_dict(path)
    np.testing.assert_array_equal(got["layer.w"], w)
    np.testing.assert_array_equal(got["idx"], idx)

    bf = np.array([[1.5, -3.0], [0.0078125, 256.0]], ml_dtypes.bfloat16)
    bf_path = tmp_path / "bf.safetensors"
    _write_safetensors(bf_path, {"bf": ("BF16", bf)})
    got = torchload.load_state_dict(bf_path)["bf"]
    assert got.dtype == ml_dtypes.bfloat16
    np.testing.assert_array_equal(got.astype(np.float32), bf.astype(np.float32))

    import jax.numpy as jnp

    nested = torchload.load_state_dict({"a": {"b": w}, "c": [jnp.asarray(idx, jnp.int32)], "n": 3, "note": "x"})
    assert set(nested) == {"a.b", "c.0", "n"}  # strings are metadata, dropped
    np.testing.assert_array_equal(nested["a.b"], w)
    assert isinstance(nested["c.0"], np.ndarray) and nested["c.0"].tolist() == [5, -7]

    # torch's own file goes through the same entry point
    assert "blocks.0.proj.weight" in torchload.load_state_dict(os.path.join(FIXTURES, "torch_state.pt"))


def test_corrupt_safetensors(tmp_path):
    path = tmp_path / "bad.safetensors"
    head = json.dumps({"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 64]}}).encode()
    path.write_bytes(struct.pack("<Q", len(head)) + head + b"\0" * 16)
    with pytest.raises(CheckpointFormatError, match="inconsistent"):
        torchload.load_safetensors(path)


def test_flatten_collision():
    with pytest.raises(CheckpointFormatError, match="twice"):
        torchload.flatten_state({"a.b": np.zeros(1), "a": {"b": np.ones(1)}})
