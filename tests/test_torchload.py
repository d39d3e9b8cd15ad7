"""Torch-free checkpoint reader: real torch.save fixtures, safetensors, and refusal of malicious pickles."""

import io
import json
import os
import pickle
import struct
import subprocess
import sys
import tarfile
import types
import warnings
import zipfile

import ml_dtypes
import numpy as np
import pytest

from ditjax import torchload
from ditjax.errors import InputError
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
    with warnings.catch_warnings():
        warnings.simplefilter("error", torchload.SkippedObjectsWarning)  # nothing unknown in torch's own file
        assert torchload.load_torch_file(os.path.join(FIXTURES, name), skip_unknown=True).keys() == got.keys()


def test_unflattened_keeps_structure():
    obj = torchload.load_torch_file(os.path.join(FIXTURES, "torch_state.pt"), flatten=False)
    assert isinstance(obj["blocks"], list) and list(obj["blocks"][0]) == ["proj", "scale"]
    assert list(obj["blocks"][0]["proj"]) == ["weight", "bias"]
    assert obj["step"] == 7 and isinstance(obj["base"], np.ndarray)


def _str(s: str) -> bytes:
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _int(n: int) -> bytes:
    return b"J" + struct.pack("<i", n) if -(1 << 31) <= n < 1 << 31 else b"\x8a\x08" + struct.pack("<q", n)


def _ops(x) -> bytes:
    """Pickle opcodes pushing `x`: an int, a tuple of them, or opcodes (bytes) as they are."""
    if isinstance(x, bytes):
        return x
    if isinstance(x, tuple):
        return b"(" + b"".join(_ops(v) for v in x) + b"t"
    return _int(x)


def _dict_ops(items: dict) -> bytes:
    """Opcodes pushing a dict of str keys; values are opcodes."""
    return b"}(" + b"".join(_str(k) + v for k, v in items.items()) + b"u"


def _tensor_ops(numel=10, offset=0, size=(10,), stride=(1,), *, storage="FloatStorage", location=None,
                rebuild=b"ctorch._utils\n_rebuild_tensor_v2\n") -> bytes:
    """Opcodes torch would write for one tensor: _rebuild_tensor_v2(storage, offset, size, stride, ...)."""
    pid = (b"(" + _str("storage") + b"ctorch\n" + storage.encode() + b"\n" + _str("0") + (location or _str("cpu"))
           + _int(numel) + b"tQ")
    return (rebuild + b"(" + pid + _ops(offset) + _ops(size) + _ops(stride)
            + b"\x89ccollections\nOrderedDict\n)Rt" + b"R")


def _handmade_tensor_pickle(numel, offset, size, stride) -> bytes:
    return b"\x80\x02" + _tensor_ops(numel, offset, size, stride) + b"."


ARANGE = np.arange(10, dtype="<f4")
# An unknown global called (REDUCE), as in every pickle that runs code; with skip_unknown it is a placeholder.
CALL_UNKNOWN = b"cos\ngetpid\n)R"


def _zip_with_pickle(path, payload: bytes, records=None, compression=zipfile.ZIP_STORED):
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        zf.writestr("archive/data.pkl", payload)
        zf.writestr("archive/byteorder", "little")
        for key, raw in (records or {}).items():
            zf.writestr(f"archive/data/{key}", raw)


def _legacy_file(path, payload: bytes, keys=("0",), tail=struct.pack("<q", 10) + ARANGE.tobytes()):
    """The legacy format: three header pickles, the object's pickle, the storage keys, then each storage."""
    with open(path, "wb") as f:
        for header in (torchload._LEGACY_MAGIC, torchload._LEGACY_PROTOCOL, {"little_endian": True}):
            pickle.dump(header, f, protocol=2)
        f.write(payload)
        pickle.dump(list(keys), f, protocol=2)
        f.write(tail)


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
        _legacy_file(path, pickle.dumps(evil, protocol=2))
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
    # a 0-d tensor at an offset, and a column-major view
    misc = tmp_path / "misc.pt"
    _zip_with_pickle(misc, b"\x80\x02" + _dict_ops({"s": _tensor_ops(offset=3, size=(), stride=()),
                                                     "t": _tensor_ops(offset=1, size=(2, 2), stride=(1, 4))}) + b".",
                     {"0": data})
    got = torchload.load_torch_file(misc)
    assert got["s"].shape == () and got["s"] == 3
    np.testing.assert_array_equal(got["t"], [[1, 5], [2, 6]])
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


# ------------------------------------------------------------------ skip_unknown: trainer checkpoints

@pytest.fixture
def omegaconf_pickles():
    """Pickles of objects whose classes are named like omegaconf's, as the reference trainer's checkpoints
    hold them (AdamW's `betas` from a Hydra config is a ListConfig). The stand-in modules are gone again when
    the file is read, so reading it cannot rely on importing them."""
    classes = {}
    with pytest.MonkeyPatch.context() as m:
        m.setitem(sys.modules, "omegaconf", types.ModuleType("omegaconf"))
        for module, name, base in [("omegaconf.listconfig", "ListConfig", list),
                                   ("omegaconf.dictconfig", "DictConfig", dict)]:
            cls = type(name, (base,), {"__module__": module})
            m.setitem(sys.modules, module, types.ModuleType(module))
            setattr(sys.modules[module], name, cls)
            classes[name] = cls
        betas = classes["ListConfig"]([0.95, 0.999])  # pickled as NEWOBJ, APPENDS and BUILD of its __dict__
        betas._metadata = {"ref_type": "Any"}
        cfg = classes["DictConfig"](lr=3e-4, betas=classes["ListConfig"]([0.9, 0.99]))  # NEWOBJ and SETITEMS
        optim = {"param_groups": [{"lr": 3e-4, "betas": betas, "params": [0]}], "state": {}}
        # [2:-1]: without PROTO and STOP, to splice into a pickle that also holds a tensor
        return pickle.dumps(optim, protocol=2)[2:-1], pickle.dumps(cfg, protocol=2)[2:-1]


def test_skip_unknown_reads_trainer_checkpoint(tmp_path, omegaconf_pickles):
    optim, cfg = omegaconf_pickles
    path = tmp_path / "trainer.ckpt"
    _zip_with_pickle(path, b"\x80\x02" + _dict_ops({"model": _dict_ops({"w": _tensor_ops()}), "optim": optim,
                                                    "cfg": cfg, "global_step": _int(10)}) + b".",
                     {"0": ARANGE.tobytes()})
    with pytest.raises(UnsafeCheckpointError, match="omegaconf.listconfig.ListConfig.*skip_unknown=True"):
        torchload.load_state_dict(path)  # the default is unchanged
    # Sorted, each global once although ListConfig is named by both pickles.
    listed = (r"2 unknown global\(s\), which flattening drops: "
              r"omegaconf\.dictconfig\.DictConfig, omegaconf\.listconfig\.ListConfig$")
    for load in (torchload.load_state_dict, torchload.load_torch_file):
        with pytest.warns(torchload.SkippedObjectsWarning, match=listed):
            sd = load(path, skip_unknown=True)
        assert set(sd) == {"model.w", "optim.param_groups.0.lr", "optim.param_groups.0.params.0", "global_step"}
        np.testing.assert_array_equal(sd["model.w"], ARANGE)
        assert sd["optim.param_groups.0.lr"] == 3e-4 and sd["global_step"] == 10
    with pytest.warns(torchload.SkippedObjectsWarning):
        obj = torchload.load_torch_file(path, flatten=False, skip_unknown=True)
    assert repr(obj["optim"]["param_groups"][0]["betas"]) == "<skipped omegaconf.listconfig.ListConfig>"


def test_reference_trainer_checkpoint_reaches_convert(tmp_path, omegaconf_pickles):
    """`convert.load_reference_state` (what from_dit_policy reads with) skips the trainer's omegaconf objects
    and strips the `model.` prefix."""
    from ditjax import convert
    optim, cfg = omegaconf_pickles
    path = tmp_path / "trainer.ckpt"
    _zip_with_pickle(path, b"\x80\x02" + _dict_ops({"model": _dict_ops({"w": _tensor_ops()}), "optim": optim,
                                                    "cfg": cfg, "global_step": _int(10)}) + b".",
                     {"0": ARANGE.tobytes()})
    with pytest.warns(torchload.SkippedObjectsWarning, match="omegaconf"):
        sd = convert.load_reference_state(path)
    assert list(sd) == ["w"]
    np.testing.assert_array_equal(sd["w"], ARANGE)


@pytest.mark.parametrize("layout", ["zip", "legacy"])
def test_skip_unknown_runs_nothing(tmp_path, layout):
    sentinel = tmp_path / "pwned"
    calls = {"system": pickle.dumps(_CallsSystem(f"touch {sentinel}"), protocol=2)[2:-1],
             "eval": b"cbuiltins\neval\n(" + _str(f"open({str(sentinel)!r}, 'w')") + b"tR"}
    payload = b"\x80\x02" + _dict_ops({"model": _dict_ops({"w": _tensor_ops()}), **calls}) + b"."
    path = tmp_path / "evil.pt"
    if layout == "zip":
        _zip_with_pickle(path, payload, {"0": ARANGE.tobytes()})
    else:
        _legacy_file(path, payload)
    with pytest.warns(torchload.SkippedObjectsWarning, match=r"builtins\.eval, (os|posix)\.system$"):
        sd = torchload.load_torch_file(path, skip_unknown=True)
    assert not sentinel.exists()
    assert list(sd) == ["model.w"]
    np.testing.assert_array_equal(sd["model.w"], ARANGE)


@pytest.mark.parametrize("tensor,message", [
    (_tensor_ops(offset=CALL_UNKNOWN), "storage offset is an object of the skipped global 'os.getpid'"),
    (_tensor_ops(size=(CALL_UNKNOWN,)), "size entry is an object of the skipped global 'os.getpid'"),
    (_tensor_ops(location=CALL_UNKNOWN), "unexpected persistent id .*<skipped os.getpid>"),
    (b"ctorch._utils\n_rebuild_parameter\n(" + CALL_UNKNOWN + b"\x89)tR", "data is an object of the skipped global"),
], ids=["offset", "size", "storage", "parameter"])
def test_skip_unknown_never_builds_a_tensor_from_a_placeholder(tmp_path, tensor, message):
    path = tmp_path / "t.pt"
    _zip_with_pickle(path, b"\x80\x02" + _dict_ops({"w": tensor}) + b".", {"0": ARANGE.tobytes()})
    with pytest.raises(UnsafeCheckpointError, match=message):
        torchload.load_torch_file(path, skip_unknown=True)


# ------------------------------------------------------------------ the reader's own objects stay untouched

@pytest.mark.parametrize("target", [b"ctorch._utils\n_rebuild_tensor_v2\n", b"ctorch._utils\n_rebuild_parameter\n",
                                    b"ccollections\nOrderedDict\n"])
def test_pickle_cannot_alter_the_allow_listed_globals(tmp_path, target):
    # BUILD with slot state (None, {...}) would setattr on whatever find_class handed out.
    evil, good = tmp_path / "evil.pt", tmp_path / "good.pt"
    _zip_with_pickle(evil, b"\x80\x02" + target + b"(N}" + _str("__defaults__") + b")stb0}.")
    _zip_with_pickle(good, b"\x80\x02" + _dict_ops({"w": _tensor_ops()}) + b".", {"0": ARANGE.tobytes()})
    with pytest.raises(InputError):
        torchload.load_torch_file(evil)
    assert torchload._rebuild_tensor_v2.__defaults__ == torchload._rebuild_parameter.__defaults__ == (False, None, None)
    np.testing.assert_array_equal(torchload.load_torch_file(good)["w"], ARANGE)


# ------------------------------------------------------------------ amplification

def test_aliases_share_one_array(tmp_path):
    # One 4 MiB tensor referenced 100 times through the pickle memo (2 bytes each) is one array, not 400 MiB.
    numel = 1 << 20
    path = tmp_path / "alias.pt"
    payload = b"\x80\x02]" + _tensor_ops(numel, size=(numel,)) + b"q\x01a" + b"h\x01a" * 99 + b"."
    _zip_with_pickle(path, payload, {"0": np.arange(numel, dtype="<f4").tobytes()})
    out = torchload.load_torch_file(path, flatten=False)
    assert len(out) == 100 and all(a is out[0] for a in out)
    np.testing.assert_array_equal(out[0][-3:], [numel - 3, numel - 2, numel - 1])


def test_expanded_views_are_capped_in_total(tmp_path):
    # A zero-stride view of a 4-byte storage may expand (4 MiB here), but 17 of them, 40 bytes of pickle each,
    # would make 68 MiB from 4 bytes: more than 16x the storage bytes plus 64 MiB.
    expanded = _tensor_ops(1, size=(1 << 20,), stride=(0,))
    one, many = tmp_path / "one.pt", tmp_path / "many.pt"
    _zip_with_pickle(one, b"\x80\x02" + _dict_ops({"w": expanded}) + b".", {"0": b"\0\0\x80?"})
    _zip_with_pickle(many, b"\x80\x02" + _dict_ops({f"w{i}": expanded for i in range(17)}) + b".",
                     {"0": b"\0\0\x80?"})
    w = torchload.load_torch_file(one)["w"]
    assert w.shape == (1 << 20,) and np.all(w == 1.0)
    with pytest.raises(CheckpointFormatError, match="implausibly"):
        torchload.load_torch_file(many)


def test_shared_lists_are_not_expanded(tmp_path):
    # "Billion laughs": each list holds the previous one twice (4 bytes a level), 2**12 paths to one tensor.
    payload = b"\x80\x02" + _tensor_ops(1, size=(1,)) + b"q\x00"
    for i in range(12):
        payload += b"]h" + bytes([i]) + b"ah" + bytes([i]) + b"aq" + bytes([i + 1])
    path = tmp_path / "laughs.pt"
    _zip_with_pickle(path, payload + b".", {"0": b"\0" * 4})
    with pytest.raises(CheckpointFormatError, match="already reached under another key"):
        torchload.load_torch_file(path)
    top = torchload.load_torch_file(path, flatten=False)  # kept as the DAG it is
    assert top[0] is top[1] and top[0][0] is top[0][1]
    shared = [np.ones(1)]
    with pytest.raises(CheckpointFormatError, match="already reached"):
        torchload.flatten_state({"a": shared, "b": shared})


def test_cycles_are_refused_by_flattening(tmp_path):
    path = tmp_path / "cycle.pt"
    _zip_with_pickle(path, b"\x80\x02]q\x00h\x00a.")  # a list that contains itself
    top = torchload.load_torch_file(path, flatten=False)
    assert top[0] is top
    with pytest.raises(CheckpointFormatError, match="cycle"):
        torchload.load_torch_file(path)


def test_shared_scalar_tuples_flatten(tmp_path):
    # Every param group of an optimizer shares its default `betas` tuple, and pickle keeps it shared.
    betas = (0.9, 0.999)
    path = tmp_path / "optim.pt"
    _zip_with_pickle(path, pickle.dumps({"param_groups": [{"lr": 0.1, "betas": betas},
                                                          {"lr": 0.2, "betas": betas}]}, protocol=2))
    sd = torchload.load_torch_file(path)
    assert set(sd) == {f"param_groups.{g}.{k}" for g in (0, 1) for k in ("lr", "betas.0", "betas.1")}
    assert sd["param_groups.1.betas.1"] == 0.999


# CPython hashes a tuple by recursing into it with no limit: a deep enough tuple used as a dict key kills the
# process (a segfault, not an exception). Each payload nests 1,000,000 tuples in a few megabytes.
_DEEP = 1_000_000
_DEEP_KEY_PAYLOADS = {
    "dict_key": b"\x80\x02}" + b"N" + b"\x85" * _DEEP + b"Ns.",  # {((((None,),),)...): None}
    # The same depth built one level per memo round trip: put, get, wrap, put again.
    "through_memo": b"\x80\x02Nq\x00" + b"h\x00\x85q\x00" * _DEEP + b"0}h\x00Ns.",
    # A storage key: the reader's own lookup would hash it.
    "storage_key": (b"\x80\x02" + _dict_ops({"w": _tensor_ops().replace(_str("0"), b"N" + b"\x85" * _DEEP, 1)})
                    + b"."),
}


@pytest.mark.parametrize("layout", ["zip", "legacy"])
@pytest.mark.parametrize("payload", sorted(_DEEP_KEY_PAYLOADS))
def test_deep_tuples_are_refused_before_unpickling(tmp_path, layout, payload):
    path = tmp_path / "deep.pt"
    if layout == "zip":
        _zip_with_pickle(path, _DEEP_KEY_PAYLOADS[payload])
    else:
        _legacy_file(path, _DEEP_KEY_PAYLOADS[payload])
    # In a child process, so that a regression fails this test instead of killing the whole suite.
    code = ("import sys\nfrom ditjax import torchload\n"
            "try:\n    torchload.load_torch_file(sys.argv[1])\n"
            "except torchload.CheckpointFormatError as e:\n    print(e)\n")
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"reader crashed (rc {done.returncode}): {done.stderr[-500:]}"
    assert done.stdout.startswith(f"{path}: tuples nested more than {torchload._MAX_DEPTH} levels deep")


def test_tuples_at_the_depth_limit_still_load(tmp_path):
    key = None
    for _ in range(torchload._MAX_DEPTH):
        key = (key,)
    path = tmp_path / "deep_ok.pt"
    _zip_with_pickle(path, pickle.dumps({"w": {key: 1}}, protocol=2))
    assert torchload.load_torch_file(path, flatten=False) == {"w": {key: 1}}
    key = (key,)
    _zip_with_pickle(path, pickle.dumps({"w": {key: 1}}, protocol=4))
    with pytest.raises(CheckpointFormatError, match="tuples nested more than"):
        torchload.load_torch_file(path)


# ------------------------------------------------------------------ zip bombs and truncated files

def test_compressed_storage_is_refused(tmp_path):
    # torch stores storages uncompressed; a deflated one could inflate a few KiB into gigabytes.
    path = tmp_path / "bomb.pt"
    _zip_with_pickle(path, b"\x80\x02" + _dict_ops({"w": _tensor_ops(1, size=(1,))}) + b".",
                     {"0": b"\0" * (1 << 16)}, compression=zipfile.ZIP_DEFLATED)
    with pytest.raises(CheckpointFormatError, match="compressed"):
        torchload.load_torch_file(path)


def test_oversized_pickle_record_is_refused_before_reading(tmp_path):
    path = tmp_path / "big_pkl.pt"
    _zip_with_pickle(path, b"\x80\x02}.")
    blob = bytearray(path.read_bytes())
    # data.pkl's central directory entry (the first) now claims 2 GiB uncompressed (the field at offset 24).
    entry = blob.index(b"PK\x01\x02")
    struct.pack_into("<I", blob, entry + 24, 1 << 31)
    path.write_bytes(bytes(blob))
    assert zipfile.ZipFile(path).getinfo("archive/data.pkl").file_size == 1 << 31
    with pytest.raises(CheckpointFormatError, match="data.pkl declares 2147483648 bytes"):
        torchload.load_torch_file(path)


@pytest.mark.parametrize("numel,count,data", [(10, -5, b""), (10, 1 << 62, b""), (1 << 40, 1 << 40, b"\0" * 4),
                                              (10, None, b"")], ids=["negative", "overflow", "huge", "no-count"])
def test_legacy_storage_count_is_checked_before_reading(tmp_path, numel, count, data):
    path = tmp_path / "legacy.pt"
    tail = (b"" if count is None else struct.pack("<q", count)) + data
    _legacy_file(path, b"\x80\x02" + _dict_ops({"w": _tensor_ops(numel, size=(1,))}) + b".", tail=tail)
    with pytest.raises(CheckpointFormatError, match=f"{path}: (storage 0|truncated)"):
        torchload.load_torch_file(path)


# ------------------------------------------------------------------ bad input: one CheckpointFormatError

def _good_zip(path):
    _zip_with_pickle(path, b"\x80\x02" + _dict_ops({"w": _tensor_ops()}) + b".", {"0": ARANGE.tobytes()})
    return path.read_bytes()


def _old_tar(path):
    with tarfile.open(path, "w") as tar:
        for name in ("sys_info", "pickle", "storages", "tensors"):
            info = tarfile.TarInfo(name)
            info.size = 6
            tar.addfile(info, io.BytesIO(b"\x80\x02}q\x00."))


def _safetensors(header):
    head = json.dumps(header).encode()
    return lambda path: path.write_bytes(struct.pack("<Q", len(head)) + head + b"\0" * 4)


def _torch_zip(payload, records=None):
    return lambda path: _zip_with_pickle(path, payload, records)


def _one_tensor(**kwargs):
    return _torch_zip(b"\x80\x02" + _dict_ops({"w": _tensor_ops(**kwargs)}) + b".", {"0": b"\0" * 80})


BAD_INPUTS = {
    "empty": (lambda p: p.write_bytes(b""), "the file is empty"),
    "text": (lambda p: p.write_bytes(b"hello world, not a checkpoint\n"), "not a torch.save file"),
    "old_tar": (_old_tar, "tar archive.*re-save it with a newer torch"),
    "partial_zip": (lambda p: p.write_bytes(_good_zip(p)[:-30]), "truncated or damaged zip, e.g. a partial download"),
    "bad_crc": (lambda p: p.write_bytes(_good_zip(p).replace(ARANGE.tobytes(), b"\1" * 40)),
                "archive/data/0 is damaged"),
    "complex": (_one_tensor(storage="ComplexFloatStorage"), "torch.ComplexFloatStorage are not supported"),
    "float8": (_one_tensor(storage="Float8_e4m3fnStorage"), "torch.Float8_e4m3fnStorage are not supported"),
    "untyped": (_one_tensor(storage="UntypedStorage"), "torch.UntypedStorage are not supported"),
    "negative_numel": (_torch_zip(b"\x80\x02" + _dict_ops({"w": _tensor_ops(-1)}) + b".", {"0": b"\0" * 7}),
                       "negative element count -1"),
    "deep_nesting": (_torch_zip(b"\x80\x02" + b"]" * 100000 + b"a" * 99999 + b"."), "nested more than 100 levels"),
    "storage_called": (_torch_zip(b"\x80\x02ctorch\nFloatStorage\n)R."), "calls torch.FloatStorage directly"),
    "size_not_tuple": (_one_tensor(size=5), "tensor's size is int 5"),
    "huge_stride": (_one_tensor(size=(1,), stride=(1 << 62,)), "bad tensor layout"),
    "deep_size": (_one_tensor(size=b"]" * 5000 + b"a" * 4999), "tensor's size entry is list"),
    "bad_opcodes": (_torch_zip(b"\x80\x02}K\x01a."), "not a readable torch.save pickle"),  # APPEND to a dict
    "huge_bytes": (_torch_zip(b"\x80\x04\x8e" + struct.pack("<Q", 1 << 62) + b"."), "not a readable torch.save"),
    "no_offsets.safetensors": (_safetensors({"w": {"dtype": "F32", "shape": [1]}}), "expected dtype, shape and"),
    "list.safetensors": (_safetensors([1, 2]), "header is a JSON list"),
    "negative_shape.safetensors": (_safetensors({"w": {"dtype": "F32", "shape": [-1, -1], "data_offsets": [0, 4]}}),
                                   "malformed shape"),
    "overflowing_shape.safetensors": (
        _safetensors({"w": {"dtype": "F32", "shape": [1 << 32, 1 << 32], "data_offsets": [0, 0]}}), "inconsistent"),
    "str_entry.safetensors": (_safetensors({"w": "x"}), "expected dtype, shape and"),
    "deep.safetensors": (lambda p: p.write_bytes(struct.pack("<Q", 10**5) + b"[" * 10**5), "header is not JSON"),
}


@pytest.mark.parametrize("name", BAD_INPUTS)
def test_bad_input_is_one_format_error(tmp_path, name):
    write, message = BAD_INPUTS[name]
    path = tmp_path / (name if name.endswith(".safetensors") else f"{name}.pt")
    write(path)
    with pytest.raises(CheckpointFormatError, match=message) as e:
        torchload.load_state_dict(path)
    assert str(e.value).startswith(f"{path}: ")
