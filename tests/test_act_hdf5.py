"""ACT / ALOHA HDF5 episodes (ditjax/data/act_hdf5.py): the layout ACT's recorders write, uncompressed (sim) and
JPEG-compressed (real ALOHA), read into episodes that train here; malformed files get errors naming the problem."""

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")
cv2 = pytest.importorskip("cv2")

from ditjax.data import __main__ as data_cli  # noqa: E402
from ditjax.data import read_episode  # noqa: E402
from ditjax.data.act_hdf5 import act_episode_files, read_act_episode  # noqa: E402
from ditjax.data.episode import EpisodeError  # noqa: E402

T, H, W = 6, 16, 24


def _frames(seed, colour=None):
    """uint8 [T, H, W, 3] RGB: smooth random images (JPEG keeps them close), or one solid colour."""
    if colour is not None:
        return np.broadcast_to(np.asarray(colour, np.uint8), (T, H, W, 3)).copy()
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (T, 4, 6, 3)).astype(np.uint8)
    return np.stack([cv2.resize(f, (W, H), interpolation=cv2.INTER_LINEAR) for f in small])


def _write(path, *, compress=False, cams=None, qpos=None, action=None, depth=False):
    rng = np.random.default_rng(0)
    cams = {"top": _frames(1), "left_wrist": _frames(2, colour=(200, 10, 0))} if cams is None else cams
    qpos = rng.normal(size=(T, 14)) if qpos is None else qpos
    action = rng.normal(size=(T, 14)) if action is None else action
    with h5py.File(path, "w") as root:
        root.attrs["sim"] = not compress
        if compress:
            root.attrs["compress"] = True
        obs = root.create_group("observations")
        images = obs.create_group("images")
        obs.create_dataset("qpos", data=qpos)
        obs.create_dataset("qvel", data=np.zeros_like(qpos))
        root.create_dataset("action", data=action)
        lengths = []
        for name, frames in sorted(cams.items()):    # h5py lists a group's members by name
            if not compress:
                images.create_dataset(name, data=frames)
                continue
            # as ALOHA's recorder: OpenCV encodes the RGB arrays (taking them for BGR), zero-padded to the longest
            encoded = [cv2.imencode(".jpg", f, [int(cv2.IMWRITE_JPEG_QUALITY), 95])[1].ravel() for f in frames]
            lengths.append([len(e) for e in encoded])
            padded = np.zeros((len(encoded), max(map(len, encoded)) + 7), np.uint8)
            for i, e in enumerate(encoded):
                padded[i, :len(e)] = e
            images.create_dataset(name, data=padded)
        if depth:
            images.create_dataset("top_depth", data=np.zeros((T, H, W), np.uint16))
        if compress:
            root.create_dataset("compress_len", data=np.asarray(lengths, np.float32))
    return cams, qpos, action


def test_uncompressed_sim_episode_reads_exactly(tmp_path):
    cams, qpos, action = _write(tmp_path / "episode_0.hdf5", depth=True)
    ep = read_act_episode(tmp_path / "episode_0.hdf5", task="sim_transfer_cube", instruction="transfer the cube")
    assert ep.cameras == ("left_wrist", "top")                    # the depth camera is skipped
    for name, frames in cams.items():
        np.testing.assert_array_equal(ep.images[name], frames)
    np.testing.assert_array_equal(ep.proprio, qpos.astype(np.float32))
    np.testing.assert_array_equal(ep.actions, action.astype(np.float32))
    assert ep.fps == 50.0 and ep.num_steps == T and ep.extra["sim"] is True and ep.task == "sim_transfer_cube"


def test_compressed_aloha_episode_decodes_with_its_colours_and_renames_cameras(tmp_path):
    cams, qpos, _ = _write(tmp_path / "episode_3.hdf5", compress=True)
    ep = read_act_episode(tmp_path / "episode_3.hdf5", cameras={"left_wrist": "cam_left_wrist"}, image_size=(8, 12))
    assert ep.cameras == ("cam_left_wrist",) and ep.images["cam_left_wrist"].shape == (T, 8, 12, 3)
    red = ep.images["cam_left_wrist"].reshape(-1, 3).mean(0)      # the stored array was RGB (200, 10, 0)
    assert red[0] > 180 and red[2] < 20, red
    full = read_act_episode(tmp_path / "episode_3.hdf5")
    got, want = full.images["top"].astype(int), cams["top"].astype(int)
    err, swapped = np.abs(got - want).mean(), np.abs(got[..., ::-1] - want).mean()
    assert err < 8 < 4 * 8 < swapped, (err, swapped)   # JPEG's chroma loss on 16x24 frames, not a channel swap
    assert full.extra["compressed"] is True
    np.testing.assert_array_equal(full.proprio, qpos.astype(np.float32))


def test_malformed_episodes_name_the_problem(tmp_path):
    _write(tmp_path / "short.hdf5", action=np.zeros((T - 1, 14)))
    with pytest.raises(EpisodeError, match="different lengths"):
        read_act_episode(tmp_path / "short.hdf5")
    _write(tmp_path / "ok.hdf5")
    with pytest.raises(EpisodeError, match=r"no camera \['front'\]; the file has"):
        read_act_episode(tmp_path / "ok.hdf5", cameras={"front": "cam_high"})
    with h5py.File(tmp_path / "noaction.hdf5", "w") as root:
        root.create_dataset("observations/qpos", data=np.zeros((T, 14)))
    with pytest.raises(EpisodeError, match="no /action dataset"):
        read_act_episode(tmp_path / "noaction.hdf5")
    (tmp_path / "junk.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(EpisodeError, match="not a readable HDF5 file"):
        read_act_episode(tmp_path / "junk.hdf5")
    with pytest.raises(EpisodeError, match="no such file or folder"):
        act_episode_files([tmp_path / "missing"])


def test_cli_converts_a_folder_in_natural_order_into_training_episodes(tmp_path, capsys):
    src = tmp_path / "act"
    src.mkdir()
    for i in (10, 2):                                                # written out of order
        _write(src / f"episode_{i}.hdf5", cams={"top": _frames(i)}, qpos=np.full((T, 14), float(i)))
    assert [p.name for p in act_episode_files([src])] == ["episode_2.hdf5", "episode_10.hdf5"]
    out = tmp_path / "data"
    assert data_cli.main(["import-act", str(src), "--out", str(out), "--camera", "top=cam_high",
                          "--task", "sim_transfer_cube", "--image-size", "8x12"]) == 0
    eps = [read_episode(out / f"episode_00000{i}.mcap") for i in (0, 1)]
    assert [float(e.proprio[0, 0]) for e in eps] == [2.0, 10.0]
    assert all(e.cameras == ("cam_high",) and e.images["cam_high"].shape == (T, 8, 12, 3) for e in eps)
    assert eps[0].task == "sim_transfer_cube" and eps[0].fps == 50.0
    _write(src / "episode_11.hdf5", action=np.zeros((T - 1, 14)))
    assert data_cli.main(["import-act", str(src / "episode_11.hdf5"), "--out", str(out)]) == 1
    assert "different lengths" in capsys.readouterr().err
