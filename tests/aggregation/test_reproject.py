"""Reprojection through the table's plane (aggregation/reproject.py) and geometry.project, against
OpenCV's projections and homography warp and the ray-cast plane scene's own renders."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import synthetic_plane as sp

from wmdagger_jax import geometry
from wmdagger_jax.aggregation import reproject

SIZE = 48
HAND_EYE = np.array([[1, 0, 0, 0], [0, 0.8, -0.6, 0.07], [0, 0.6, 0.8, -0.11], [0, 0, 0, 1]], np.float32)  # the sim's


def _psnr(a, b, mask=None):
  d = (a.astype(np.float64) - b.astype(np.float64)) ** 2
  mse = d[mask].mean() if mask is not None else d.mean()
  return 10 * np.log10(255.0 ** 2 / max(mse, 1e-12))


def _fisheye(size=SIZE):
  K = np.array([[0.5 * size, 0, size / 2], [0, 0.5 * size, size / 2], [0, 0, 1]], np.float32)
  return geometry.fisheye(K, np.array([0.02, -0.005, 0.001, 0.0], np.float32), size, size)


def _pose(t, yaw=0.0):
  q = np.asarray(geometry.quat_multiply(np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], np.float32), sp.DOWN))
  return np.concatenate([np.asarray(t, np.float32), q]).astype(np.float32)


def _cam_T(pose, hand_eye=np.eye(4, dtype=np.float32)):
  return np.asarray(geometry.camera_pose(geometry.pose_to_matrix(jnp.asarray(pose[:3]), jnp.asarray(pose[3:7])),
                                         jnp.asarray(hand_eye)), np.float64)


def test_project_inverts_pixel_rays_and_matches_opencv():
  rng = np.random.default_rng(0)
  pts = np.concatenate([rng.uniform(-0.5, 0.5, (200, 2)), rng.uniform(0.2, 2.0, (200, 1))], axis=1)
  for cam in (sp.make_camera(SIZE), _fisheye()):
    rays = np.asarray(geometry.pixel_rays(cam)) * rng.uniform(0.3, 3.0, (SIZE, SIZE, 1))
    uv, valid = geometry.project(cam, jnp.asarray(rays, jnp.float32))
    v, u = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5, indexing="ij")
    assert np.asarray(valid).all()
    np.testing.assert_allclose(np.asarray(uv), np.stack([u, v], -1), atol=2e-3)
    K = np.asarray(cam.K, np.float64)
    if cam.model == "pinhole":
      ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, None)
    else:
      ref, _ = cv2.fisheye.projectPoints(pts[None], np.zeros(3), np.zeros(3), K, np.asarray(cam.dist, np.float64))
    got, ok = geometry.project(cam, jnp.asarray(pts, jnp.float32))
    assert np.asarray(ok).all()
    np.testing.assert_allclose(np.asarray(got), ref.reshape(-1, 2), atol=2e-3)
  _, behind = geometry.project(sp.make_camera(SIZE), jnp.array([[0.1, 0.0, -1.0], [0.0, 0.0, 1.0]]))
  assert np.asarray(behind).tolist() == [False, True]


def test_plane_maps_match_a_brute_force_ray_cast_and_opencv_projection():
  """Each destination pixel's ray hits z = plane_z at a point (numpy, one pixel at a time) that
  cv2.projectPoints puts where plane_maps says, for a pinhole and a fisheye camera; a ray that rises
  (the camera tilted to see above the horizon) is invalid."""
  plane_z = 0.02
  src = _cam_T(_pose([0.4, 0.5, 0.3], 0.3), HAND_EYE)  # a rotation that is not its own transpose
  tilt = np.asarray(geometry.quat_to_matrix(jnp.asarray(geometry.axis_angle_to_quat(jnp.array([1.1, 0.0, 0.0])))))
  for cam in (sp.make_camera(SIZE), _fisheye()):
    for dst in (_cam_T(_pose([0.43, 0.47, 0.33], 0.1)), _cam_T(_pose([0.43, 0.47, 0.33])) @ np.block(
        [[tilt, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])):
      maps = geometry.plane_maps(cam, jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), plane_z)
      uv, valid = map(np.asarray, maps)
      rays = np.asarray(geometry.pixel_rays(cam), np.float64)
      K, dist = np.asarray(cam.K, np.float64), np.asarray(cam.dist, np.float64)
      rvec, _ = cv2.Rodrigues(src[:3, :3].T)
      tvec = -src[:3, :3].T @ src[:3, 3]
      hits, want_valid = [], []
      for i in range(SIZE):
        for j in range(SIZE):
          d = dst[:3, :3] @ rays[i, j]
          s = (plane_z - dst[2, 3]) / d[2] if abs(d[2]) > 1e-12 else -1.0
          want_valid.append(s > 0)
          hits.append(dst[:3, 3] + max(s, 0.0) * d)
      want_valid = np.array(want_valid).reshape(SIZE, SIZE)
      in_front = (np.array(hits) - src[:3, 3]) @ src[:3, :3]
      want_valid &= (in_front[:, 2] > 0).reshape(SIZE, SIZE) if cam.model == "pinhole" else True
      np.testing.assert_array_equal(valid, want_valid)
      ahead = want_valid & (in_front[:, 2] > 0).reshape(SIZE, SIZE)  # OpenCV's domain (the fisheye sees behind too)
      pts = np.array(hits)[ahead.reshape(-1)]
      if cam.model == "pinhole":
        ref, _ = cv2.projectPoints(pts, rvec, tvec, K, None)
      else:
        ref, _ = cv2.fisheye.projectPoints(pts[None], rvec, tvec, K, dist)
      np.testing.assert_allclose(uv[ahead], ref.reshape(-1, 2), atol=5e-3, rtol=1e-4)
  assert not want_valid.all() and want_valid.any()  # the tilted camera sees the horizon


def test_warp_equals_opencv_homography_and_the_scene_render():
  """A pinhole frame of the plane scene reprojected to another pose: inside the image it is
  cv2.warpPerspective with the plane's homography H = K (R - t n^T / d) K^-1 (numpy), and close to
  that pose's own render, far closer than the source frame itself."""
  cam, he, tex = sp.make_camera(SIZE), HAND_EYE, sp.make_texture(3, tiles=6)
  a, b = _pose([0.40, 0.50, 0.30], 0.2), _pose([0.43, 0.48, 0.28], 0.25)
  img_a, img_b = sp.render(np.stack([a, b]), cam, he, tex)
  Ta, Tb = _cam_T(a, he), _cam_T(b, he)
  uv, valid = map(np.asarray, geometry.plane_maps(cam, jnp.asarray(Ta, jnp.float32), jnp.asarray(Tb, jnp.float32)))
  got = reproject.warp(img_a, uv, valid, keep=None, inpaint_radius=0)
  # homography from b's pixels to a's: X_a = R X_b + t with R = Ra^T Rb, t = Ra^T (ob - oa); the plane in
  # b's frame: n_b . X_b = d_b with n_b = Rb^T e_z, d_b = -ob_z (z = 0)
  R, t = Ta[:3, :3].T @ Tb[:3, :3], Ta[:3, :3].T @ (Tb[:3, 3] - Ta[:3, 3])
  n_b, d_b = Tb[:3, :3].T @ np.array([0.0, 0.0, 1.0]), -Tb[2, 3]
  K = np.asarray(cam.K, np.float64)
  # pixel-centre convention: cv2's integer pixel i is our i + 0.5
  S = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
  H = np.linalg.inv(S) @ K @ (R + np.outer(t, n_b) / d_b) @ np.linalg.inv(K) @ S
  ref = cv2.warpPerspective(img_a, H, (SIZE, SIZE), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
  inside = valid & (uv[..., 0] > 1) & (uv[..., 1] > 1) & (uv[..., 0] < SIZE - 1) & (uv[..., 1] < SIZE - 1)
  assert inside.mean() > 0.7
  assert np.abs(got[inside].astype(int) - ref[inside].astype(int)).max() <= 2
  assert _psnr(got, img_b, inside) > _psnr(img_a, img_b, inside) + 8


def test_gripper_mask_and_warp_keep_the_gripper_and_fill_the_holes():
  rng = np.random.default_rng(1)
  frames = rng.integers(0, 256, (20, 16, 16, 3), dtype=np.uint8)
  frames[:, :4, 5:11] = [40, 40, 50]  # the "gripper": the same pixels in every frame
  frames[:, 15, 0] = [40, 40, 50] + rng.integers(0, 3, (20, 3))  # nearly constant: under the threshold too
  keep = reproject.gripper_mask(frames)
  want = np.zeros((16, 16), bool)
  want[:4, 5:11] = True
  want[15, 0] = True
  np.testing.assert_array_equal(keep, want)
  with pytest.raises(ValueError, match="frames"):
    reproject.gripper_mask(frames[0])
  img = frames[0]
  v, u = np.meshgrid(np.arange(16) + 0.5, np.arange(16) + 0.5, indexing="ij")
  same = reproject.warp(img, np.stack([u, v], -1), np.ones((16, 16), bool), keep)
  np.testing.assert_array_equal(same, img)  # the identity map: nothing moves, no hole
  shifted = reproject.warp(img, np.stack([u - 3, v], -1), np.ones((16, 16), bool), keep)
  np.testing.assert_array_equal(shifted[keep], img[keep])  # the gripper stays where it is
  np.testing.assert_array_equal(shifted[8:15, 3:], img[8:15, :-3])  # the scene moves by 3 pixels
  # a pixel that samples outside the image or the source's gripper is a hole, inpainted from around it
  col, row = np.arange(16)[None, :], np.arange(16)[:, None]
  hole = ~keep & ((col < 3) | ((row < 4) & (col >= 8) & (col <= 13)))
  hole[15, 3] = True  # samples the nearly constant pixel (15, 0)
  raw = cv2.remap(img, (u - 3.5).astype(np.float32), (v - 0.5).astype(np.float32), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE)
  np.testing.assert_array_equal(shifted[~hole], np.where(keep[..., None], img, raw)[~hole])
  assert (shifted[hole] != raw[hole]).any(axis=-1).mean() > 0.8
  # with fill (a generator's frame at the target pose) the holes are fill's pixels, the rest unchanged
  fill = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
  filled = reproject.warp(img, np.stack([u - 3, v], -1), np.ones((16, 16), bool), keep, fill=fill)
  np.testing.assert_array_equal(filled[hole], fill[hole])
  np.testing.assert_array_equal(filled[~hole], shifted[~hole])


def test_a_plane_above_the_camera_is_refused():
  cam = sp.make_camera(SIZE)
  img = np.zeros((1, SIZE, SIZE, 3), np.uint8)
  src = np.concatenate([_pose([0.4, 0.5, 0.3]), [1.0]])[None].astype(np.float32)
  with pytest.raises(ValueError, match="data.table_plane_z"):
    reproject.reproject_clips(img, src, src[:, None], cam, np.eye(4, dtype=np.float32), plane_z=0.5)
  out = reproject.reproject_clips(img, src, src[:, None], cam, np.eye(4, dtype=np.float32), plane_z=0.0)
  assert out.shape == (1, 1, SIZE, SIZE, 3)
  with pytest.raises(ValueError, match="fill"):
    reproject.reproject_clips(img, src, src[:, None], cam, np.eye(4, dtype=np.float32), fill=img)


def test_reproject_clips_fill_takes_the_holes_from_the_given_frames():
  """A pose far enough from the source that part of the target view is unseen: with fill those pixels
  are the fill frame's, the seen ones those of the inpainted reprojection (the same warp)."""
  cam, he, tex = sp.make_camera(SIZE), HAND_EYE, sp.make_texture(3, tiles=6)
  a, b = _pose([0.40, 0.50, 0.30], 0.2), _pose([0.50, 0.44, 0.30], 0.5)
  img_a, img_b = sp.render(np.stack([a, b]), cam, he, tex)
  src = np.concatenate([a, [1.0]])[None].astype(np.float32)
  dst = np.concatenate([b, [1.0]])[None, None].astype(np.float32)
  inpainted = reproject.reproject_clips(img_a[None], src, dst, cam, he)[0, 0]
  fill = np.full((1, 1, SIZE, SIZE, 3), 7, np.uint8)
  filled = reproject.reproject_clips(img_a[None], src, dst, cam, he, fill=fill)[0, 0]
  Ta, Tb = _cam_T(a, he), _cam_T(b, he)
  uv, valid = map(np.asarray, geometry.plane_maps(cam, jnp.asarray(Ta, jnp.float32), jnp.asarray(Tb, jnp.float32)))
  hole = ~valid | (uv[..., 0] < 0) | (uv[..., 1] < 0) | (uv[..., 0] > SIZE) | (uv[..., 1] > SIZE)
  assert 0.05 < hole.mean() < 0.6
  np.testing.assert_array_equal(filled[hole], 7)
  np.testing.assert_array_equal(filled[~hole], inpainted[~hole])
  assert _psnr(filled, img_b, ~hole) > _psnr(img_a, img_b, ~hole) + 5


def test_neighbour_frames_order():
  assert reproject.neighbour_frames(10, 4, 1) == [4]
  assert reproject.neighbour_frames(10, 4, 5) == [4, 3, 5, 2, 6]
  assert reproject.neighbour_frames(10, 0, 4) == [0, 1, 2, 3]  # the episode's start: only later frames
  assert reproject.neighbour_frames(3, 1, 9) == [1, 0, 2]  # no more frames than the episode holds
  # brute force: every index of the episode, sorted by |j - m| with the earlier first at a tie
  for length, m, views in [(7, 3, 7), (12, 10, 6), (5, 4, 2)]:
    want = sorted(range(length), key=lambda j: (abs(j - m), j))[:views]
    assert reproject.neighbour_frames(length, m, views) == want
  with pytest.raises(ValueError, match="views"):
    reproject.neighbour_frames(10, 4, 0)


def test_a_second_view_fills_the_pixels_the_first_did_not_see():
  """Reprojected to a far pose b, frame a leaves holes; a second frame c taken near b fills them with the
  scene's own pixels (the render at b), and where a sees, a's reprojection is kept exactly."""
  cam, he, tex = sp.make_camera(SIZE), HAND_EYE, sp.make_texture(3, tiles=6)
  a, b, c = _pose([0.40, 0.50, 0.30], 0.2), _pose([0.50, 0.44, 0.30], 0.5), _pose([0.49, 0.45, 0.31], 0.45)
  img_a, img_b, img_c = sp.render(np.stack([a, b, c]), cam, he, tex)
  act = lambda p: np.concatenate([p, [1.0]]).astype(np.float32)  # noqa: E731
  dst = act(b)[None, None]
  only_a = reproject.reproject_clips(img_a[None], act(a)[None], dst, cam, he)[0, 0]
  both = reproject.reproject_clips(np.stack([img_a, img_c])[None], np.stack([act(a), act(c)])[None], dst, cam, he)[0, 0]
  Ta, Tb = _cam_T(a, he), _cam_T(b, he)
  uv, valid = map(np.asarray, geometry.plane_maps(cam, jnp.asarray(Ta, jnp.float32), jnp.asarray(Tb, jnp.float32)))
  hole = ~valid | (uv[..., 0] < 0) | (uv[..., 1] < 0) | (uv[..., 0] > SIZE) | (uv[..., 1] > SIZE)
  assert hole.mean() > 0.05
  np.testing.assert_array_equal(both[~hole], only_a[~hole])
  assert _psnr(both, img_b, hole) > _psnr(only_a, img_b, hole) + 6  # the holes now hold the scene
  assert _psnr(both, img_b) > _psnr(only_a, img_b) + 3
  with pytest.raises(ValueError, match=r"\[N, V, 8\]"):
    reproject.reproject_clips(np.stack([img_a, img_c])[None], act(a)[None], dst, cam, he)


def test_several_fills_in_one_pass_equal_one_call_each():
  """fills=(None, fill): the inpainted and the filled frames of the same clips from one pass are the two
  single calls' frames exactly, with two views, a gripper mask and several target poses."""
  cam, he, tex = sp.make_camera(SIZE), HAND_EYE, sp.make_texture(3, tiles=6)
  a, b, c = _pose([0.40, 0.50, 0.30], 0.2), _pose([0.50, 0.44, 0.30], 0.5), _pose([0.47, 0.46, 0.31], 0.4)
  img_a, img_c = sp.render(np.stack([a, c]), cam, he, tex)
  act = lambda p: np.concatenate([p, [1.0]]).astype(np.float32)  # noqa: E731
  images = np.stack([img_a, img_c])[None]
  src = np.stack([act(a), act(c)])[None]
  dst = np.stack([act(b), act(c), act(a)])[None]
  keep = np.zeros((SIZE, SIZE), bool)
  keep[-4:, :6] = True
  fill = np.random.default_rng(0).integers(0, 256, (1, 3, SIZE, SIZE, 3), dtype=np.uint8)
  inpainted, filled = reproject.reproject_clips(images, src, dst, cam, he, keep=keep, fills=(None, fill))
  np.testing.assert_array_equal(inpainted, reproject.reproject_clips(images, src, dst, cam, he, keep=keep))
  np.testing.assert_array_equal(filled, reproject.reproject_clips(images, src, dst, cam, he, keep=keep, fill=fill))
  assert (inpainted != filled).any()  # the first pose leaves holes, so the two differ there
  with pytest.raises(ValueError, match="not both"):
    reproject.reproject_clips(images, src, dst, cam, he, fill=fill, fills=(None,))
  with pytest.raises(ValueError, match="fill"):
    reproject.reproject_clips(images, src, dst, cam, he, fills=(None, fill[:, :2]))


def test_sample_is_bilinear_with_the_edge_outside_and_agrees_with_opencv():
  """sample at random sub-pixel points, some outside the image: a brute-force bilinear interpolation
  (numpy, one pixel at a time, the edge pixel outside) rounded to uint8, and cv2.remap with
  BORDER_REPLICATE (OpenCV 5's exact weights; OpenCV 4 rounds the point to 1/32 px). The holes: the
  points outside, the invalid ones and those whose 2 x 2 neighbourhood touches a kept pixel, against
  cv2.remap of the mask."""
  rng = np.random.default_rng(3)
  h = w = 12
  img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
  keep = np.zeros((h, w), bool)
  keep[:3, 4:8] = True
  uv = rng.uniform(-1.5, w + 1.5, (h, w, 2)).astype(np.float32)
  uv[~keep] = np.where(rng.random((int((~keep).sum()), 1)) < 0.5, uv[~keep],  # half of them exactly on a pixel
                       np.round(uv[~keep]) + 0.5)
  valid = rng.random((h, w)) > 0.1
  got, hole = reproject.sample(img, uv, valid, keep)
  ref, ref_hole = np.zeros_like(img), np.zeros((h, w), bool)
  for i in range(h):
    for j in range(w):
      x, y = float(uv[i, j, 0]) - 0.5, float(uv[i, j, 1]) - 0.5
      x0, y0 = int(np.floor(x)), int(np.floor(y))
      acc, touches = np.zeros(3), False
      for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
          acc += wx * wy * img[min(max(yy, 0), h - 1), min(max(xx, 0), w - 1)]
          outside = not (0 <= yy < h and 0 <= xx < w)
          touches |= wx * wy > 1e-3 and (outside or keep[min(max(yy, 0), h - 1), min(max(xx, 0), w - 1)])
      ref[i, j] = np.clip(np.round(acc), 0, 255)
      off = not valid[i, j] or x < -0.5 or y < -0.5 or x > w - 0.5 or y > h - 0.5
      ref_hole[i, j] = (off or touches) and not keep[i, j]
  seen = valid
  assert np.abs(got[seen].astype(int) - ref[seen].astype(int)).max() <= 1  # float32 against float64 at .5 ties
  assert (got[seen] != ref[seen]).mean() < 0.02
  np.testing.assert_array_equal(hole, ref_hole)
  mx = np.where(valid, uv[..., 0] - 0.5, -10).astype(np.float32)
  my = np.where(valid, uv[..., 1] - 0.5, -10).astype(np.float32)
  cv = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
  tol = 1 if int(cv2.__version__.split(".")[0]) >= 5 else 8
  assert np.abs(got[seen].astype(int) - cv[seen].astype(int)).max() <= tol
  hidden = cv2.remap(keep.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=1.0)
  if tol == 1:
    off = ~valid | (mx < -0.5) | (my < -0.5) | (mx > w - 0.5) | (my > h - 0.5)
    np.testing.assert_array_equal(hole, (off | (hidden > 1e-3)) & ~keep)
