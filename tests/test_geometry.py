"""geometry.py against independent references: numpy formulas, OpenCV (cv2.fisheye, cv2.Rodrigues)
and a plain double loop over pixels."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmdagger_jax import geometry as g

RNG = np.random.default_rng(0)


def random_quat(rng, n=None):
  q = rng.normal(size=(4,) if n is None else (n, 4))
  return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rodrigues(aa):
  return cv2.Rodrigues(np.asarray(aa, np.float64).reshape(3, 1))[0]


def rot_x(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ---------------------------------------------------------------------------- quaternions


def test_quat_to_matrix_matches_hand_built_rotations():
  for a in (0.3, -1.2, np.pi / 2):
    qx = np.array([np.cos(a / 2), np.sin(a / 2), 0, 0])
    qz = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])
    np.testing.assert_allclose(g.quat_to_matrix(jnp.asarray(qx)), rot_x(a), atol=1e-6)
    np.testing.assert_allclose(g.quat_to_matrix(jnp.asarray(qz)), rot_z(a), atol=1e-6)


def test_axis_angle_matches_opencv_rodrigues_both_ways():
  aa = RNG.normal(size=(64, 3)) * RNG.uniform(0, 3.0, size=(64, 1))
  aa = np.concatenate([aa, [[1e-10, 0, 0], [0, 0, 0]]])
  q = np.asarray(g.axis_angle_to_quat(jnp.asarray(aa)))
  for i in range(len(aa)):
    np.testing.assert_allclose(np.asarray(g.quat_to_matrix(jnp.asarray(q[i]))), rodrigues(aa[i]), atol=1e-5)
  back = np.asarray(g.quat_to_axis_angle(jnp.asarray(q)))
  for i in range(len(aa)):
    np.testing.assert_allclose(rodrigues(back[i]), rodrigues(aa[i]), atol=1e-5)
  assert np.all(np.linalg.norm(back, axis=-1) <= np.pi + 1e-5)


def test_multiply_is_matrix_product_and_conjugate_is_inverse():
  a, b = random_quat(RNG, 32), random_quat(RNG, 32)
  ab = np.asarray(g.quat_multiply(jnp.asarray(a), jnp.asarray(b)))
  Ra, Rb = np.asarray(g.quat_to_matrix(jnp.asarray(a))), np.asarray(g.quat_to_matrix(jnp.asarray(b)))
  np.testing.assert_allclose(np.asarray(g.quat_to_matrix(jnp.asarray(ab))), Ra @ Rb, atol=1e-5)
  ident = np.asarray(g.quat_multiply(jnp.asarray(a), g.quat_conjugate(jnp.asarray(a))))
  np.testing.assert_allclose(np.abs(ident), np.tile([1, 0, 0, 0], (32, 1)), atol=1e-6)


def test_rotate_matches_matrix():
  q, v = random_quat(RNG, 16), RNG.normal(size=(16, 3))
  R = np.asarray(g.quat_to_matrix(jnp.asarray(q)))
  np.testing.assert_allclose(np.asarray(g.quat_rotate(jnp.asarray(q), jnp.asarray(v))),
                             np.einsum("nij,nj->ni", R, v), atol=1e-5)


def test_matrix_to_quat_round_trip_including_half_turns():
  q = random_quat(RNG, 64)
  half = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0.8, 0], [1e-4, 0.6, 0, 0.8]])
  q = np.concatenate([q, half / np.linalg.norm(half, axis=1, keepdims=True)])
  R = np.stack([rodrigues(cv2.Rodrigues(np.asarray(g.quat_to_matrix(jnp.asarray(x)), np.float64))[0])
                for x in q])
  back = np.asarray(g.matrix_to_quat(jnp.asarray(R, jnp.float32)))
  assert np.all(back[:, 0] >= 0)
  np.testing.assert_allclose(np.abs(np.sum(back * q, axis=-1)), 1.0, atol=1e-5)  # same rotation (q ~ -q)


def test_rot6d_round_trip():
  R = np.asarray(g.quat_to_matrix(jnp.asarray(random_quat(RNG, 8))))
  np.testing.assert_allclose(np.asarray(g.rot6d_to_matrix(g.matrix_to_rot6d(jnp.asarray(R)))), R, atol=1e-5)


def test_transforms_compose_and_invert():
  t, q = RNG.normal(size=(5, 3)), random_quat(RNG, 5)
  T = np.asarray(g.pose_to_matrix(jnp.asarray(t), jnp.asarray(q)))
  np.testing.assert_allclose(np.asarray(g.invert_transform(jnp.asarray(T))), np.linalg.inv(T), atol=1e-5)
  t2, q2 = g.matrix_to_pose(jnp.asarray(T))
  np.testing.assert_allclose(np.asarray(t2), t, atol=1e-6)
  np.testing.assert_allclose(np.abs(np.sum(np.asarray(q2) * q, -1)), 1.0, atol=1e-5)


def test_non_unit_quaternion_is_rejected_by_name():
  with pytest.raises(ValueError, match="q must be a unit quaternion"):
    g.pose_to_matrix(jnp.zeros(3), jnp.array([1.0, 0.1, 0, 0]))
  g.pose_to_matrix(jnp.zeros(3), g.quat_normalize(jnp.array([1.0, 0.1, 0, 0])))  # explicit fix works


# ---------------------------------------------------------------------------- cameras


K_PIN = np.array([[52.0, 0.4, 31.0], [0, 49.0, 33.5], [0, 0, 1]])


def test_pinhole_rays_are_normalised_inverse_intrinsics():
  cam = g.pinhole(K_PIN, 24, 32)
  rays = np.asarray(g.pixel_rays(cam))
  Kinv = np.linalg.inv(K_PIN)
  for v in range(24):
    for u in range(32):
      r = Kinv @ np.array([u + 0.5, v + 0.5, 1.0])
      np.testing.assert_allclose(rays[v, u], r / np.linalg.norm(r), atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fisheye_rays_match_cv2_undistort(seed):
  rng = np.random.default_rng(seed)
  h, w = 60, 80
  f = rng.uniform(40, 55)  # field of view below 180 degrees, where cv2.fisheye converges
  K = np.array([[f, 0, w / 2 + rng.uniform(-2, 2)], [0, f * rng.uniform(0.95, 1.05), h / 2 + rng.uniform(-2, 2)],
                [0, 0, 1]])
  D = np.array([rng.uniform(-0.05, 0.1), rng.uniform(-0.03, 0.03), rng.uniform(-0.01, 0.01), rng.uniform(-0.003, 0.003)])
  rays = np.asarray(g.pixel_rays(g.fisheye(K, D, h, w)))
  u, v = rng.integers(0, w, 200), rng.integers(0, h, 200)
  pts = np.stack([u + 0.5, v + 0.5], -1).reshape(-1, 1, 2).astype(np.float64)
  und = cv2.fisheye.undistortPoints(pts, K, D).reshape(-1, 2)
  ref = np.concatenate([und, np.ones((len(und), 1))], -1)
  ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
  assert np.all(np.abs(und) < 1e3), "cv2 marked pixels as invalid: the test camera is too wide"
  np.testing.assert_allclose(rays[v, u], ref, atol=2e-5)
  # and the rays project back onto their pixels with cv2's forward model
  proj, _ = cv2.fisheye.projectPoints(rays[v, u].reshape(-1, 1, 3).astype(np.float64), np.zeros(3), np.zeros(3), K, D)
  np.testing.assert_allclose(proj.reshape(-1, 2), pts.reshape(-1, 2), atol=1e-3)


def test_resize_scales_intrinsics_for_pixel_centres():
  cam = g.pinhole(K_PIN, 64, 64).resize(16, 8)
  rays = np.asarray(g.pixel_rays(cam))
  # pixel (u, v) of the small grid covers [8u, 8u+8) x [4v, 4v+4) of the big one: same centre ray
  big_u, big_v = 8 * (3 + 0.5), 4 * (5 + 0.5)
  r = np.linalg.inv(K_PIN) @ np.array([big_u, big_v, 1.0])
  np.testing.assert_allclose(rays[5, 3], r / np.linalg.norm(r), atol=1e-6)


def test_camera_dict_round_trip_and_bad_inputs():
  cam = g.fisheye(K_PIN, [0.1, 0.01, 0, 0], 24, 32)
  back = g.camera_from_dict(g.camera_to_dict(cam))
  np.testing.assert_allclose(np.asarray(back.K), K_PIN, atol=1e-6)
  assert (back.model, back.height, back.width) == ("fisheye", 24, 32)
  with pytest.raises(ValueError, match="K must be a 3x3"):
    g.pinhole(np.eye(4), 8, 8)
  with pytest.raises(ValueError, match="dist_coeffs"):
    g.fisheye(K_PIN, [0.1, 0.2], 8, 8)
  with pytest.raises(ValueError, match="lacks 'K'"):
    g.camera_from_dict({"model": "pinhole", "height": 2, "width": 2})


# ---------------------------------------------------------------------------- action2image


def action_from_camera(T_cam, hand_eye, grip):
  """The EE action whose camera (EE @ hand_eye) has pose T_cam."""
  T_ee = T_cam @ np.linalg.inv(hand_eye)
  t, q = g.matrix_to_pose(jnp.asarray(T_ee, jnp.float32))
  return np.concatenate([np.asarray(t), np.asarray(q), [grip]]).astype(np.float32)


def reference_action2image(anchor, actions, rays_fn, h, w, hand_eye, kind="action2image", frame="world",
                           shift="unit"):
  """Plain double loop over pixels, matrices built with cv2.Rodrigues-free numpy."""
  def cam_pose(a):
    w_, x, y, z = a[3:7]
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w_ * z), 2 * (x * z + w_ * y)],
                  [2 * (x * y + w_ * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w_ * x)],
                  [2 * (x * z - w_ * y), 2 * (y * z + w_ * x), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, a[:3]
    T = T @ hand_eye
    return T[:3, :3], T[:3, 3]
  Ra, oa = cam_pose(anchor.astype(np.float64))
  out = np.zeros((len(actions), h, w, 7))
  for i, a in enumerate(actions.astype(np.float64)):
    R, o = cam_pose(a)
    for v in range(h):
      for u in range(w):
        r = rays_fn(u, v)
        da, d, do = Ra @ r, R @ r, o - oa
        if frame == "anchor":
          da, d, do = Ra.T @ da, Ra.T @ d, Ra.T @ do
        if kind == "plucker":
          out[i, v, u] = [*np.cross(do, d), *d, a[7]]
        else:
          s = d - da
          n = np.linalg.norm(s)
          if shift == "unit":
            s = s / n if n > 1e-6 else np.zeros(3)
          out[i, v, u] = [*do, *s, a[7]]
  return out


HAND_EYE = np.asarray(g.pose_to_matrix(jnp.array([0.0, 0.05, 0.08]),
                                       g.axis_angle_to_quat(jnp.array([0.2, -0.1, 0.05]))), np.float64)


def _motions():
  T0 = np.eye(4)
  T0[:3, :3], T0[:3, 3] = rodrigues([2.8, 0.3, -0.2]), [0.4, -0.1, 0.6]
  anchor = action_from_camera(T0, HAND_EYE, 1.0)
  trans, roll, six = [], [], []
  for i in range(1, 4):
    T = T0.copy()
    T[:3, 3] += T0[:3, :3] @ np.array([0.01 * i, -0.02 * i, 0.03 * i])
    trans.append(action_from_camera(T, HAND_EYE, 1.0 - 0.2 * i))
    T = T0.copy()
    T[:3, :3] = T0[:3, :3] @ rot_z(0.1 * i)  # about the optical axis (camera z)
    roll.append(action_from_camera(T, HAND_EYE, 1.0))
    T = T0.copy()
    T[:3, :3] = T0[:3, :3] @ rodrigues([0.05 * i, -0.03 * i, 0.02])
    T[:3, 3] += np.array([0.02, 0.01 * i, -0.015 * i])
    six.append(action_from_camera(T, HAND_EYE, 0.5))
  return anchor, {"translation": np.stack(trans), "optical_roll": np.stack(roll), "six_dof": np.stack(six)}


@pytest.mark.parametrize("motion", ["translation", "optical_roll", "six_dof"])
@pytest.mark.parametrize("kind,frame,shift", [("action2image", "world", "unit"), ("action2image", "anchor", "unit"),
                                              ("action2image", "world", "raw"), ("action2image", "anchor", "raw"),
                                              ("plucker", "world", "unit")])
def test_action2image_matches_pixel_loop_pinhole(motion, kind, frame, shift):
  anchor, motions = _motions()
  actions = motions[motion]
  h, w = 6, 8
  cam = g.pinhole(K_PIN / np.array([[8], [8], [1]]), h, w)
  Kinv = np.linalg.inv(np.asarray(cam.K, np.float64))
  def rays_fn(u, v):
    r = Kinv @ np.array([u + 0.5, v + 0.5, 1])
    return r / np.linalg.norm(r)
  ref = reference_action2image(anchor, actions, rays_fn, h, w, HAND_EYE, kind, frame, shift)
  out = np.asarray(g.action2image(anchor, actions, cam, jnp.asarray(HAND_EYE, jnp.float32), kind=kind, frame=frame,
                                  shift=shift))
  assert out.shape == (3, h, w, 7)
  np.testing.assert_allclose(out, ref, atol=2e-4)
  if kind == "action2image" and shift == "raw" and motion != "translation":
    # |d_{t+i} - d_t| = 2 sin(angle / 2) of the ray's turn: the magnitude grows with the rotation
    mag = np.linalg.norm(out[..., 3:6], axis=-1).mean(axis=(1, 2))
    assert np.all(np.diff(mag) > 0), mag
  if motion == "translation" and kind == "action2image":
    if shift == "unit":
      assert np.all(out[..., 3:6] == 0)  # d_{t+i} = d_t: zero directional shift
    else:  # the raw difference of equal rays: float32 rounding only
      np.testing.assert_allclose(out[..., 3:6], 0, atol=1e-6)
    np.testing.assert_allclose(out[..., 6], np.broadcast_to(actions[:, None, None, 7], (3, h, w)))
  if motion == "optical_roll":
    np.testing.assert_allclose(out[..., :3] if kind == "action2image" else 0, 0, atol=1e-5)  # centre fixed


def test_action2image_fisheye_matches_pixel_loop_with_cv2_rays():
  anchor, motions = _motions()
  h, w = 6, 8
  K = np.array([[3.5, 0, 4.1], [0, 3.4, 2.9], [0, 0, 1]])
  D = np.array([0.08, -0.01, 0.004, -0.001])
  def rays_fn(u, v):
    x = cv2.fisheye.undistortPoints(np.array([[[u + 0.5, v + 0.5]]]), K, D).reshape(2)
    r = np.array([x[0], x[1], 1.0])
    return r / np.linalg.norm(r)
  ref = reference_action2image(anchor, motions["six_dof"], rays_fn, h, w, HAND_EYE)
  out = np.asarray(g.action2image(anchor, motions["six_dof"], g.fisheye(K, D, h, w), jnp.asarray(HAND_EYE, jnp.float32)))
  np.testing.assert_allclose(out, ref, atol=5e-4)


def test_action2image_at_latent_resolution_equals_resized_camera():
  anchor, motions = _motions()
  cam = g.pinhole(K_PIN, 64, 64)
  he = jnp.asarray(HAND_EYE, jnp.float32)
  a = g.action2image(anchor, motions["six_dof"], cam, he, height=8, width=8)
  b = g.action2image(anchor, motions["six_dof"], cam.resize(8, 8), he)
  assert a.shape == (3, 8, 8, 7)
  np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=0)


def test_jit_and_vmap_over_batches_match_eager():
  anchor, motions = _motions()
  cam = g.pinhole(K_PIN, 16, 16)
  he = jnp.asarray(HAND_EYE, jnp.float32)
  anchors = np.stack([anchor] * 3)
  batch = np.stack([motions["translation"], motions["optical_roll"], motions["six_dof"]])
  fn = jax.jit(jax.vmap(lambda an, ac: g.action2image(an, ac, cam, he)))
  out = np.asarray(fn(anchors, batch))
  for i in range(3):
    np.testing.assert_allclose(out[i], np.asarray(g.action2image(anchors[i], batch[i], cam, he)), atol=5e-5)


def test_action2image_rejects_bad_inputs_by_name():
  anchor, motions = _motions()
  cam = g.pinhole(K_PIN, 8, 8)
  he = jnp.asarray(HAND_EYE, jnp.float32)
  acts = motions["six_dof"].copy()
  acts[1, 3] += 0.2
  with pytest.raises(ValueError, match=r"actions\[\.\.\., 3:7\] \(quaternion\) must be a unit quaternion"):
    g.action2image(anchor, acts, cam, he)
  acts = motions["six_dof"].copy()
  acts[2, 0] = np.nan
  with pytest.raises(ValueError, match=r"actions contains NaN or inf \(first at index \(2, 0\)\)"):
    g.action2image(anchor, acts, cam, he)
  with pytest.raises(ValueError, match=r"anchor_action must have shape \[\.\.\., 8\]"):
    g.action2image(anchor[:7], motions["six_dof"], cam, he)
  with pytest.raises(ValueError, match="actions must have 2 dimensions"):
    g.action2image(anchor, motions["six_dof"][None], cam, he)
  with pytest.raises(ValueError, match="hand_eye must have shape"):
    g.action2image(anchor, motions["six_dof"], cam, he[:3])
  bad = motions["six_dof"].copy()
  bad[0, 7] = 1.5
  with pytest.raises(ValueError, match="gripper"):
    g.action2image(anchor, bad, cam, he)
