"""envs.render against mujoco.Renderer (segmentation, depth) and analytic cases; jit/vmap consistency."""

import os

# The GL backend is read when mujoco's rendering module is imported; the reference images are made in a
# subprocess (below), so this only matters if this module is the first to import mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

import functools
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import render
from envs.show import contact_sheet

SCENE = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="red" rgba="0.9 0.1 0.1 1"/></asset>
  <worldbody>
    <light dir="0.3 0.2 -1" pos="0 0 3" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.6 0.6 0.6 1"/>
    <geom name="table" type="plane" pos="0 0 0.001" size="0.4 0.3 0.1" rgba="0.3 0.5 0.3 1"/>
    <geom name="box" type="box" pos="0.1 0.05 0.1" size="0.05 0.08 0.1" euler="0 0 30" material="red"/>
    <geom name="ball" type="sphere" pos="-0.15 0.1 0.06" size="0.06" rgba="0.1 0.3 0.9 1"/>
    <geom name="hidden" type="sphere" pos="-0.1 -0.25 0.1" size="0.05" group="3"/>
    <geom name="clear" type="sphere" pos="0.2 -0.2 0.1" size="0.05" rgba="1 1 1 0"/>
    <body name="arm" pos="0 -0.15 0.2" euler="20 40 0">
      <freejoint/>
      <geom name="cap" type="capsule" size="0.03 0.08" rgba="0.9 0.8 0.1 1"/>
      <geom name="cyl" type="cylinder" pos="0.12 0 0" size="0.04 0.05" rgba="0.2 0.8 0.8 1"/>
      <geom name="ell" type="ellipsoid" pos="-0.12 0 0" size="0.03 0.05 0.07" rgba="0.8 0.2 0.8 1"/>
      <camera name="wrist" pos="0 0 0.15" fovy="70"/>
    </body>
    <camera name="top" pos="0 0 1.0" fovy="60"/>
    <camera name="side" pos="0.9 -0.6 0.5" xyaxes="0.55 0.83 0 -0.3 0.2 0.93" fovy="45"/>
    <camera name="track" mode="targetbody" target="arm" pos="-0.6 0.6 0.6"/>
  </worldbody>
</mujoco>
"""
CAMS = ("top", "side", "wrist", "track")

# Reference renderer, run in a fresh process so the GL backend can be chosen (and fail) without touching this
# one. Tessellation is raised so the reference approximates the exact surfaces we ray-cast: at MuJoCo's
# default 28 slices a close-up capsule is off by up to 7% in depth. Sites and tendons are hidden: we draw geoms.
_REFERENCE = r"""
import sys, numpy as np, mujoco
m = mujoco.MjModel.from_binary_path(sys.argv[1])
z = np.load(sys.argv[2])
m.vis.quality.numslices, m.vis.quality.numstacks, m.vis.quality.numquads = 200, 100, 8
h, w = int(z["h"]), int(z["w"])
r = mujoco.Renderer(m, h, w)
opt = mujoco.MjvOption()
opt.sitegroup[:] = 0
opt.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = 0
d = mujoco.MjData(m)
segs, depths = [], []
for qpos, mpos, mquat in zip(z["qpos"], z["mocap_pos"], z["mocap_quat"]):
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = qpos, mpos, mquat
    mujoco.mj_forward(m, d)
    for cam in z["cams"]:
        r.enable_segmentation_rendering(); r.update_scene(d, str(cam), opt); s = r.render()
        r.disable_segmentation_rendering()
        segs.append(np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1))
        r.enable_depth_rendering(); r.update_scene(d, str(cam), opt); depths.append(r.render())
        r.disable_depth_rendering()
n = len(z["qpos"])
np.savez(sys.argv[3], seg=np.reshape(segs, (n, len(z["cams"]), h, w)),
         depth=np.reshape(depths, (n, len(z["cams"]), h, w)))
"""


@functools.lru_cache(maxsize=None)
def _gl_backend():
    """First MUJOCO_GL backend that renders here, or None; the reason is printed."""
    model = mujoco.MjModel.from_xml_string(SCENE)
    errors = []
    for backend in dict.fromkeys([os.environ.get("MUJOCO_GL", "egl"), "egl", "osmesa"]):
        try:
            _reference(model, [mujoco.MjData(model)], ("top",), 8, 8, backend=backend)
            return backend
        except RuntimeError as err:
            errors.append(f"{backend}: {str(err).strip().splitlines()[-1] if str(err).strip() else err}")
    print("no OpenGL backend for mujoco.Renderer:", "; ".join(errors))
    return None


def _reference(model, datas, cams, h, w, *, backend=None):
    """mujoco.Renderer segmentation int32[N, C, H, W] and depth float32[N, C, H, W] of host states."""
    backend = backend or _gl_backend()
    if backend is None:
        pytest.skip("no OpenGL backend (EGL or OSMesa) for mujoco.Renderer; parity not checked")
    with tempfile.TemporaryDirectory() as tmp:
        mujoco.mj_saveModel(model, os.path.join(tmp, "m.mjb"), None)
        np.savez(os.path.join(tmp, "s.npz"), qpos=[d.qpos for d in datas], mocap_pos=[d.mocap_pos for d in datas],
                 mocap_quat=[d.mocap_quat for d in datas], cams=list(cams), h=h, w=w)
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        proc = subprocess.run([sys.executable, "-c", _REFERENCE, *(os.path.join(tmp, f) for f in
                                                                  ("m.mjb", "s.npz", "out.npz"))],
                              env=env, capture_output=True, text=True, timeout=300)
        if proc.returncode:
            raise RuntimeError(proc.stderr)
        out = np.load(os.path.join(tmp, "out.npz"))
        return out["seg"], out["depth"]


def _parity(name, ours_seg, ours_depth, ref_seg, ref_depth, cams):
    """Per camera: >= 97% equal segmentation, < 1% relative depth error wherever both see the same geom."""
    for c, cam in enumerate(cams):
        agree = float(np.mean(ours_seg[c] == ref_seg[c]))
        same = (ours_seg[c] == ref_seg[c]) & (ref_seg[c] >= 0)
        rel = np.abs(ours_depth[c] - ref_depth[c])[same] / ref_depth[c][same]
        worst = float(rel.max()) if rel.size else 0.0
        print(f"parity {name}/{cam}: segmentation {agree:.2%} agree, depth max rel err {worst:.2e} "
              f"over {same.sum()} px")
        assert agree >= 0.97, f"{name}/{cam}: segmentation agrees on only {agree:.2%} of pixels"
        assert worst < 0.01, f"{name}/{cam}: depth differs by {worst:.2%} where both hit the same geom"


def _host_states(model, n, seed=0):
    """n host states of `model` with the free body moved around (deterministic)."""
    rng = np.random.default_rng(seed)
    datas = []
    for i in range(n):
        d = mujoco.MjData(model)
        if i:
            d.qpos[:3] += rng.uniform(-0.05, 0.05, 3)
            quat = rng.normal(size=4)
            d.qpos[3:7] = quat / np.linalg.norm(quat)
        mujoco.mj_forward(model, d)
        datas.append(d)
    return datas


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(SCENE)
    renderer = render.make_renderer(model, CAMS, 64, 64, depth=True, segmentation=True, shadows=True)
    return model, renderer, jax.jit(renderer)


def test_parity_inline_scene(scene):
    model, _, fn = scene
    datas = _host_states(model, 2)
    ref_seg, ref_depth = _reference(model, datas, CAMS, 64, 64)
    for i, d in enumerate(datas):
        frames = fn(mjx.put_data(model, d))
        _parity(f"inline[{i}]", np.asarray(frames.seg), np.asarray(frames.depth), ref_seg[i], ref_depth[i], CAMS)


def test_parity_inline_scene_128():
    model = mujoco.MjModel.from_xml_string(SCENE)
    d = _host_states(model, 1)[0]
    frames = jax.jit(render.make_renderer(model, ("side",), 128, 128, depth=True, segmentation=True))(
        mjx.put_data(model, d))
    ref_seg, ref_depth = _reference(model, [d], ("side",), 128, 128)
    _parity("inline128", np.asarray(frames.seg), np.asarray(frames.depth), ref_seg[0], ref_depth[0], ("side",))


def _tasks():
    try:
        import envs
    except Exception:  # noqa: BLE001  (the envs package is optional for these tests)
        return []
    from envs.tasks import REGISTRY
    # a contact variant renders its base task's scene (the same geoms), so it is not rendered again
    return [t for t in getattr(envs, "TASKS", ()) if getattr(REGISTRY[t], "contacts", "listed") == "listed"]


@pytest.mark.parametrize("task", _tasks())
def test_parity_task_scene(task):
    import envs
    env = envs.make(task, cameras=())
    model = env.mj_model
    # The scene as the MJCF places it (MuJoCo C forward kinematics): no JAX reset to compile per task.
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    cams = tuple(model.camera(i).name for i in range(model.ncam))
    frames = render.make_renderer(model, cams, 64, 64, depth=True, segmentation=True)(d)
    ref_seg, ref_depth = _reference(model, [d], cams, 64, 64)
    _parity(task, np.asarray(frames.seg), np.asarray(frames.depth), ref_seg[0], ref_depth[0], cams)


ANALYTIC = """
<mujoco>
  <worldbody>
    <geom name="ball" type="sphere" pos="0 0 -2" size="0.5"/>
    <geom name="block" type="box" pos="5 0 -1.5" size="0.3 0.2 0.25"/>
    <camera name="at_ball" pos="0 0 0" fovy="40"/>
    <camera name="at_block" pos="5 0 0" fovy="30"/>
  </worldbody>
</mujoco>
"""


def test_analytic_depth_sphere_and_box_face():
    model = mujoco.MjModel.from_xml_string(ANALYTIC)
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    n = 33  # odd: the centre pixel's ray is the optical axis
    frames = render.render(model, d, ("at_ball", "at_block"), height=n, width=n, depth=True, segmentation=True)
    depth, seg = np.asarray(frames.depth), np.asarray(frames.seg)
    # Pixel rays (x, y, -1) in camera frame, from the pinhole model with pixel centres.
    u = (2 * (np.arange(n) + 0.5) / n - 1)
    # Sphere: nearest root of |t (x, y, -1) - (0, 0, -2)|^2 = r^2, in float64.
    half = np.tan(np.deg2rad(40) / 2)
    x, y = np.meshgrid(u * half, -u * half)
    a, b, c = x * x + y * y + 1, -2.0, 4 - 0.25
    disc = b * b - a * c
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    hit = np.isfinite(t)
    assert depth[0, n // 2, n // 2] == pytest.approx(1.5, rel=1e-5)
    np.testing.assert_array_equal(seg[0] == 0, hit)
    np.testing.assert_allclose(depth[0][hit], t[hit], rtol=1e-4)
    # Box face at depth 1.25 facing the camera: constant depth, footprint |x|<=0.3, |y|<=0.2 at that depth.
    half = np.tan(np.deg2rad(30) / 2)
    x, y = np.meshgrid(u * half * 1.25, -u * half * 1.25)
    face = (np.abs(x) <= 0.3) & (np.abs(y) <= 0.2)
    np.testing.assert_array_equal(seg[1] == 1, face)
    np.testing.assert_allclose(depth[1][face], 1.25, rtol=1e-4)
    zfar = model.vis.map.zfar * model.stat.extent
    np.testing.assert_allclose(depth[1][~face], zfar, rtol=1e-6)
    assert np.all(seg[1][~face] == -1)


def test_lights_off_scene_and_image_orientation():
    """Without a light MuJoCo shades by its headlight alone (ambient 0.1 + diffuse 0.4 by default); without
    either, the fallback camera light (0.1 + 0.7). A ball up and to the right of the optical axis is drawn in
    the image's top-right quarter (row 0 is the top, nothing mirrored)."""
    xml = ANALYTIC.replace('<geom name="block" type="box"', '<geom name="block" type="box" rgba="0.5 0.5 0.5 1"')
    for headlight, shade in (("", 0.1 + 0.4), ('<visual><headlight active="0"/></visual>', 0.1 + 0.7)):
        model = mujoco.MjModel.from_xml_string(xml.replace("<worldbody>", headlight + "<worldbody>"))
        assert model.nlight == 0
        d = mujoco.MjData(model)
        mujoco.mj_forward(model, d)
        rgb = np.asarray(render.render(model, d, ("at_block",), height=33, width=33).rgb)
        np.testing.assert_allclose(rgb[0, 16, 16], 255 * 0.5 * shade, atol=2)   # the face is normal to the view
    model = mujoco.MjModel.from_xml_string(ANALYTIC.replace('pos="0 0 -2" size="0.5"', 'pos="0.6 0.3 -2" size="0.2"'))
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    seg = np.asarray(render.render(model, d, ("at_ball",), height=32, width=48, segmentation=True).seg)[0]
    rows, cols = np.nonzero(seg == 0)
    # pinhole with a vertical fovy of 40 degrees: row = (1 - y / (z tan 20)) * H / 2, col = (1 + x / (z tan 20 * W / H)) * W / 2
    half = np.tan(np.deg2rad(20))
    assert abs(rows.mean() + 0.5 - (1 - 0.3 / 2 / half) * 16) < 1.0
    assert abs(cols.mean() + 0.5 - (1 + 0.6 / 2 / (half * 1.5)) * 24) < 1.0


def test_jit_vmap_match_one_by_one(scene):
    model, renderer, fn = scene
    datas = [mjx.put_data(model, d) for d in _host_states(model, 3, seed=2)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *datas)
    batched = jax.jit(jax.vmap(renderer))(batch)
    for i, d in enumerate(datas):
        single = fn(d)
        np.testing.assert_array_equal(np.asarray(batched.seg[i]), np.asarray(single.seg))
        np.testing.assert_allclose(np.asarray(batched.depth[i]), np.asarray(single.depth), rtol=1e-6)
        diff = np.abs(np.asarray(batched.rgb[i], int) - np.asarray(single.rgb, int))
        assert diff.max() <= 1, f"world {i}: vmap and single rgb differ by {diff.max()}"
    eager = renderer(datas[0])
    np.testing.assert_array_equal(np.asarray(eager.seg), np.asarray(fn(datas[0]).seg))
    assert batched.rgb.shape == (3, len(CAMS), 64, 64, 3) and batched.rgb.dtype == jnp.uint8


def test_visibility_materials_and_shading(scene):
    model, _, fn = scene
    d = _host_states(model, 1)[0]
    frames = fn(mjx.put_data(model, d))
    seg, rgb = np.asarray(frames.seg), np.asarray(frames.rgb)
    gid = {model.geom(i).name: i for i in range(model.ngeom)}
    assert not np.isin(seg, [gid["hidden"], gid["clear"]]).any(), "group-3 or alpha-0 geom was drawn"
    top = CAMS.index("top")
    # The finite table plane covers the image centre; the infinite floor is seen around it.
    assert seg[top, 32, 32] in (gid["table"], gid["box"], gid["ball"], gid["cap"], gid["cyl"], gid["ell"])
    assert seg[top, 0, 0] == gid["floor"]
    box_px = rgb[top][seg[top] == gid["box"]].astype(float)
    assert box_px.size and np.all(box_px[:, 0] > 2 * box_px[:, 1]), "material rgba (red) not used"
    ball_px = rgb[top][seg[top] == gid["ball"]].astype(float)
    assert np.all(ball_px[:, 2] > ball_px[:, 0]), "geom rgba (blue) not used"
    # Lambert shading: a sphere seen from above is brighter in its centre than at its rim.
    ys, xs = np.nonzero(seg[top] == gid["ball"])
    r2 = (ys - ys.mean()) ** 2 + (xs - xs.mean()) ** 2
    assert ball_px[np.argmin(r2), 2] > ball_px[np.argmax(r2), 2]


def test_shadows_darken_only_occluded_floor(scene):
    model, _, fn = scene
    d = mjx.put_data(model, _host_states(model, 1)[0])
    lit = jax.jit(render.make_renderer(model, CAMS, 64, 64, segmentation=True))(d)
    shadowed = fn(d)
    np.testing.assert_array_equal(np.asarray(lit.seg), np.asarray(shadowed.seg))
    a, b = np.asarray(lit.rgb, int).sum(-1), np.asarray(shadowed.rgb, int).sum(-1)
    assert np.all(b <= a + 1), "shadows made a pixel brighter"
    darker = (b < a - 10)[CAMS.index("top")]
    assert 0.01 < darker.mean() < 0.5, f"{darker.mean():.1%} of the top view is in shadow"


def test_randomization_is_keyed():
    model = mujoco.MjModel.from_xml_string(SCENE)
    d = mjx.put_data(model, _host_states(model, 1)[0])
    rand = render.Randomization(light_angle=0.5, color_scale=0.3, camera_pos=0.0, camera_angle=0.0)
    renderer = render.make_renderer(model, ("top",), 32, 32, segmentation=True, randomize=rand)
    fn = jax.jit(renderer)
    plain, a, a2, b = fn(d), fn(d, jax.random.key(0)), fn(d, jax.random.key(0)), fn(d, jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(a.rgb), np.asarray(a2.rgb))
    assert not np.array_equal(np.asarray(a.rgb), np.asarray(b.rgb))
    assert not np.array_equal(np.asarray(plain.rgb), np.asarray(a.rgb))
    for f in (a, b):  # colours and light only: the geometry is untouched
        np.testing.assert_array_equal(np.asarray(f.seg), np.asarray(plain.seg))
    moved = jax.jit(render.make_renderer(model, ("top",), 32, 32, segmentation=True,
                                         randomize=render.Randomization(0, 0, 0.05, 0.05)))(d, jax.random.key(0))
    assert np.mean(np.asarray(moved.seg) != np.asarray(plain.seg)) > 0.01, "camera jitter moved nothing"


def test_frames_and_errors():
    model = mujoco.MjModel.from_xml_string(ANALYTIC)
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    frames = render.render(model, d, ("at_ball",), height=4, width=6)
    assert frames.rgb.shape == (1, 4, 6, 3) and frames.depth is None and frames.seg is None
    assert len(jax.tree.leaves(frames)) == 1
    with pytest.raises(ValueError, match="at_ball"):
        render.make_renderer(model, ("nope",), 8, 8)
    mesh = mujoco.MjModel.from_xml_string("""
      <mujoco><asset><mesh name="tet" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
      <worldbody><geom name="m" type="mesh" mesh="tet"/><camera name="c" pos="0 0 3"/></worldbody></mujoco>""")
    with pytest.raises(ValueError, match="MESH"):
        render.make_renderer(mesh, ("c",), 8, 8)
    with pytest.raises(TypeError, match="MjModel"):
        render.make_renderer(mjx.put_model(model), ("at_ball",), 8, 8)


def test_contact_sheet_layout():
    images = {"a": np.zeros((16, 20, 3), np.uint8), "b": np.full((16, 20, 3), 200, np.uint8)}
    sheet = contact_sheet(images, label_height=10)
    assert sheet.shape == (26, 44, 3) and sheet.dtype == np.uint8
    assert np.all(sheet[10:, 24:] == 200) and np.all(sheet[10:, :20] == 0)
