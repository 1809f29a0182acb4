"""Reprojection of a real frame to other camera poses through the table's plane: the novel views that
geometry alone gives, with no learning.

An eye-in-hand camera over a table sees mostly the table and what lies flat on it. For each pixel of the
target camera its ray is intersected with the plane z = plane_z (world frame, metres; the sim's table top
is 0: `data.table_plane_z`), the point is projected into the source camera (`geometry.plane_maps` and
`geometry.project`, pinhole or fisheye) and the source image is sampled there (bilinear, on the device, in
cv2.remap's convention). Pixels the source cannot supply are holes: rays that miss the plane (above the
horizon), points outside the source image or behind it, and points the gripper hides in the source. Holes
are filled by OpenCV's inpainting (Telea, on the host's CPUs). The gripper is fixed in the camera's frame,
so its pixels (`gripper_mask`: those whose colour does not change over the demos' frames) are copied from
the source as they are.

What it is for (RESULTS.md, 2026-12-24, twenty-second session): the corrective clips are pure
translations of the camera over a nearly static scene, so their true frames are, up to parallax above the
table and disocclusions, reprojections of I_m. On 48 clips of the 5-shot push plan this reprojection is
closer to the simulator than either trained generator, in PSNR and far more in where the objects are.
It is used as a frame source of the filter stage's fidelity table and as the diagnostic method
`reproject_pivot` (methods/oracle_wm.py): every recovery frame replaced by the reprojection of I_m to
its pose, labels unchanged. With `fill` the holes take a generator's frame of the same pose instead of the
inpainting: the world model's, for the departures `wm_dagger_reproject(_no_filter)` (methods/wm_dagger.py)
and the fidelity table's `reproject_wm` source. With several views (`filter.reproject_views`) the pixels
I_m did not see come from the demo's neighbouring frames first. It is not the paper's method and no
default uses it.
"""

from __future__ import annotations

import concurrent.futures

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from wmdagger_jax import geometry, parallel
from wmdagger_jax.aggregation import rollout
from wmdagger_jax.data.episodes import shared_camera
from wmdagger_jax.models.world_model import frame_actions

GRIPPER_MAX_STD = 12.0  # the gripper: pixels whose colour's std over the demos' frames is below this (0-255)
INPAINT_RADIUS = 3.0   # pixels, cv2.inpaint's neighbourhood


def gripper_mask(frames: np.ndarray, max_std: float = GRIPPER_MAX_STD) -> np.ndarray:
  """bool [H, W]: the pixels whose colour stays put over frames [T, H, W, 3] (uint8): per pixel the largest
  of its three channels' standard deviations over T is below max_std. For an eye-in-hand camera these
  are the gripper's pixels (it moves with the camera); pass frames from episodes that move."""
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) < 2:
    raise ValueError(f"gripper_mask needs frames [T >= 2, H, W, 3], got shape {frames.shape}")
  return frames.astype(np.float32).std(axis=0).max(axis=-1) < max_std


def demos_gripper_mask(demos, max_std: float = GRIPPER_MAX_STD) -> np.ndarray:
  """`gripper_mask` over every frame of the demos."""
  return gripper_mask(np.concatenate([np.asarray(ep["image"]) for ep in demos]), max_std)


def _bilinear(image, x, y, border=None):
  """float32 [h, w, C]: image [H, W, C] sampled bilinearly at x, y [h, w] (cv2.remap's grid: pixel centres
  at integers), outside the image its edge pixels (border None, as cv2.BORDER_REPLICATE) or the value
  `border` (cv2.BORDER_CONSTANT). The weights are exact (no fixed-point table): OpenCV 5's remap to
  within float32 rounding (OpenCV 4 rounds the sample point to 1/32 px first)."""
  H, W = image.shape[:2]
  x = jnp.clip(x, -2.0, W + 1.0)  # further out samples the same border: keeps floor() finite
  y = jnp.clip(y, -2.0, H + 1.0)
  x0, y0 = jnp.floor(x), jnp.floor(y)
  fx, fy = x - x0, y - y0
  out = 0.0
  for dy, wy in ((0, 1 - fy), (1, fy)):
    for dx, wx in ((0, 1 - fx), (1, fx)):
      xi, yi = x0 + dx, y0 + dy
      v = image[jnp.clip(yi, 0, H - 1).astype(jnp.int32), jnp.clip(xi, 0, W - 1).astype(jnp.int32)]
      if border is not None:
        inside = (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
        v = jnp.where(inside[..., None], v, border)
      out = out + (wx * wy)[..., None] * v
  return out


def _sample(image, uv, valid, keep):
  """`sample` on the device: (uint8 [H, W, 3], bool hole [H, W]); keep is bool [H, W] or None."""
  h, w = image.shape[:2]
  mx = jnp.where(valid, uv[..., 0] - 0.5, -10.0)  # cv2.remap's grid: pixel centres at integers
  my = jnp.where(valid, uv[..., 1] - 0.5, -10.0)
  out = jnp.clip(jnp.round(_bilinear(image.astype(jnp.float32), mx, my)), 0, 255).astype(jnp.uint8)
  hole = ~valid | (mx < -0.5) | (my < -0.5) | (mx > w - 0.5) | (my > h - 0.5)
  if keep is not None:
    hidden = _bilinear(keep.astype(jnp.float32)[..., None], mx, my, border=1.0)[..., 0]
    hole = (hole | (hidden > 1e-3)) & ~keep
  return out, hole


def _gather(images, uvs, valids, keep):
  """`gather_views` on the device, for images [V, H, W, 3], uvs [V, H, W, 2], valids [V, H, W]."""
  out, hole = _sample(images[0], uvs[0], valids[0], keep)
  for v in range(1, images.shape[0]):
    other, other_hole = _sample(images[v], uvs[v], valids[v], keep)
    out = jnp.where((hole & ~other_hole)[..., None], other, out)
    hole = hole & other_hole
  return out, hole


_gather_batch = jax.jit(jax.vmap(_gather, in_axes=(0, 0, 0, None)))


def sample(image: np.ndarray, uv: np.ndarray, valid: np.ndarray, keep: np.ndarray | None = None):
  """(uint8 [H, W, 3], bool hole [H, W]): image [H, W, 3] sampled at uv [H, W, 2] (`geometry.plane_maps`,
  bilinear, the edge pixels outside) and its holes: the pixels that are not valid, sample outside the
  image, or sample (bilinearly, any weight above 1e-3) a `keep` pixel (bool [H, W], the gripper) of the
  source; `keep` pixels are never holes."""
  return gather_views(np.asarray(image)[None], np.asarray(uv)[None], np.asarray(valid)[None], keep)


def gather_views(images: np.ndarray, uvs: np.ndarray, valids: np.ndarray, keep: np.ndarray | None = None):
  """(uint8 [H, W, 3], bool hole [H, W]): one target view gathered from V source views, images [V, H, W, 3]
  with their maps uvs [V, H, W, 2] and valids [V, H, W] (`sample`): each pixel from the first view in
  which it is not a hole; hole marks the pixels no view sees (`fill_holes` finishes the frame)."""
  keep = None if keep is None else np.asarray(keep, bool)
  out, hole = jax.device_get(_gather_batch(np.asarray(images)[None], np.asarray(uvs, np.float32)[None],
                                           np.asarray(valids, bool)[None], keep))
  return np.array(out[0]), np.array(hole[0])


def _inpaint(image: np.ndarray, hole: np.ndarray, radius: float = INPAINT_RADIUS) -> np.ndarray:
  """uint8 [H, W, 3]: image's hole pixels (bool [H, W]) inpainted by OpenCV's Telea within `radius` px
  (image itself when there is no hole or radius is 0)."""
  if not hole.any() or radius <= 0:
    return image
  return cv2.inpaint(np.ascontiguousarray(image), hole.astype(np.uint8), radius, cv2.INPAINT_TELEA)


def fill_holes(gathered: np.ndarray, hole: np.ndarray, first: np.ndarray, keep: np.ndarray | None = None,
               inpaint_radius: float = INPAINT_RADIUS, fill: np.ndarray | None = None, pool=None) -> np.ndarray:
  """uint8 [B, H, W, 3]: `gather_views`' frames gathered [B, H, W, 3] with their holes [B, H, W] inpainted
  (each frame that has one; on the threads of `pool`, a concurrent.futures executor, when given: OpenCV
  releases the GIL) or, with fill [B, H, W, 3], taken from fill, and the `keep` pixels copied from the
  first views' images `first` [B, H, W, 3]; gathered is not modified, so one gathering can be finished
  with several fills."""
  if fill is None:
    out = np.array(gathered)
    holed = np.flatnonzero(hole.any(axis=(1, 2)))
    run = map if pool is None else pool.map
    for i, frame in zip(holed, run(lambda g, h: _inpaint(g, h, inpaint_radius), gathered[holed], hole[holed])):
      out[i] = frame
  else:
    out = np.where(hole[..., None], np.asarray(fill), gathered)
  if keep is not None:
    out[:, keep] = first[:, keep]
  return out


def warp_views(images: np.ndarray, uvs: np.ndarray, valids: np.ndarray, keep: np.ndarray | None = None,
               inpaint_radius: float = INPAINT_RADIUS, fill: np.ndarray | None = None) -> np.ndarray:
  """uint8 [H, W, 3]: one target view from V source views, images [V, H, W, 3] with their maps uvs [V, H, W, 2]
  and valids [V, H, W] (`sample`): each pixel from the first view in which it is not a hole, the pixels no
  view sees inpainted (or, with fill [H, W, 3], taken from fill), and the `keep` pixels copied from the
  first view (`gather_views`, then `fill_holes`)."""
  out, hole = gather_views(images, uvs, valids, keep)
  fill = None if fill is None else np.asarray(fill)[None]
  return fill_holes(out[None], hole[None], np.asarray(images)[:1], keep, inpaint_radius, fill)[0]


def warp(image: np.ndarray, uv: np.ndarray, valid: np.ndarray, keep: np.ndarray | None = None,
         inpaint_radius: float = INPAINT_RADIUS, fill: np.ndarray | None = None) -> np.ndarray:
  """uint8 [H, W, 3]: image [H, W, 3] sampled at uv [H, W, 2] (`geometry.plane_maps`), the holes (`sample`)
  inpainted (or, with fill [H, W, 3], taken from fill) and the `keep` pixels (bool [H, W], the gripper)
  copied from image: `warp_views` of one view."""
  return warp_views(image[None], uv[None], valid[None], keep, inpaint_radius, fill)


def reproject_clips(images: np.ndarray, src_actions: np.ndarray, actions: np.ndarray, camera: geometry.Camera,
                    hand_eye: np.ndarray, plane_z: float = 0.0, keep: np.ndarray | None = None,
                    batch: int = 4096, fill: np.ndarray | None = None, fills=None):
  """uint8 [N, T, H, W, 3]: each images[n] [H, W, 3], seen from the pose src_actions[n] [8] (an action
  [t, q, g] of the end effector), reprojected to the poses actions[n] [T, 8] through the plane z = plane_z
  (`geometry.plane_maps`, `warp_views`); keep: the gripper's pixels (`gripper_mask`) or None; fill: None
  (holes inpainted) or uint8 [N, T, H, W, 3], the frame each hole's pixels are taken from.
  Several views: images [N, V, H, W, 3] and src_actions [N, V, 8]; each target pixel comes from the first
  view (images[n, 0]) where it sees it, else from the other views in the order of their camera's distance
  to the target camera, nearest first.
  fills: instead of fill, a sequence of fills (each None or [N, T, H, W, 3]): a tuple of outputs, one per
  fill, from one pass of the plane maps and the sampling (the inpainted and the composited frames of the
  same clips at the cost of one)."""
  images, src_actions, actions = np.asarray(images), np.asarray(src_actions), np.asarray(actions)
  if fills is not None and fill is not None:
    raise ValueError("reproject_clips: pass fill or fills, not both")
  if images.ndim == 4:
    images, src_actions = images[:, None], src_actions[:, None]
  n, t = actions.shape[:2]
  v = images.shape[1] if images.ndim == 5 else 0
  if images.ndim != 5 or images.shape[0] != n or src_actions.shape != (n, v, 8) or actions.shape[2:] != (8,):
    raise ValueError(f"reproject_clips: images {images.shape}, src_actions {src_actions.shape} and actions "
                     f"{actions.shape} must be [N, H, W, 3] (or [N, V, H, W, 3]), [N, 8] (or [N, V, 8]) and [N, T, 8]")
  frame = images.shape[2:]
  fill_list = [fill] if fills is None else list(fills)
  for f in fill_list:
    if f is not None and np.shape(f) != (n, t) + frame:
      raise ValueError(f"reproject_clips: fill {np.shape(f)} must be the frames [N, T, H, W, 3] = "
                       f"{(n, t) + frame} at the target poses")
  fill_rows = [None if f is None else np.asarray(f).reshape((n * t,) + frame) for f in fill_list]
  if frame[:2] != (camera.height, camera.width):
    raise ValueError(f"images of {frame[:2]} for a camera of {(camera.height, camera.width)}")
  he = jnp.asarray(hand_eye, jnp.float32)
  src_T = np.asarray(geometry.camera_pose(geometry.action_to_matrix(jnp.asarray(src_actions.reshape(-1, 8))), he))
  low = float(src_T[:, 2, 3].min())
  if not plane_z < low:
    raise ValueError(f"the table's plane z = {plane_z} (data.table_plane_z) is not below every source camera "
                     f"(the lowest at z = {low:.4f} m): expected the table's height in the same world frame as "
                     f"the actions")
  src_T = src_T.reshape(n, v, 4, 4)
  dst_T = np.asarray(geometry.camera_pose(geometry.action_to_matrix(jnp.asarray(actions.reshape(-1, 8))), he))
  maps = jax.jit(jax.vmap(jax.vmap(lambda s, d: geometry.plane_maps(camera, s, d, plane_z), in_axes=(0, None))))
  src_rows = np.repeat(np.arange(n), t)
  outs = [np.empty((n * t,) + frame, np.uint8) for _ in fill_list]
  keep = None if keep is None else np.asarray(keep, bool)
  step = max(1, batch // v)
  # the sampling on the device, a batch of frames at a time; the inpainting (OpenCV, which releases the
  # GIL) of the frames with holes on every CPU the process may use
  with concurrent.futures.ThreadPoolExecutor(max_workers=parallel.host_cpus()) as pool:
    for lo in range(0, n * t, step):
      rows = np.arange(lo, min(n * t, lo + step))
      src = src_rows[rows]
      dist = np.linalg.norm(src_T[src, 1:, :3, 3] - dst_T[rows, None, :3, 3], axis=-1)  # [B, V - 1]
      order = np.concatenate([np.zeros((len(rows), 1), np.int64), 1 + np.argsort(dist, axis=-1, kind="stable")], 1)
      uv, valid = maps(np.take_along_axis(src_T[src], order[..., None, None], axis=1), dst_T[rows])
      gathered, hole = jax.device_get(_gather_batch(images[src[:, None], order], uv, valid, keep))
      first = images[src, 0]
      for out, fill_r in zip(outs, fill_rows):
        out[lo:lo + len(rows)] = fill_holes(gathered, hole, first, keep, fill=None if fill_r is None else fill_r[rows],
                                            pool=pool)
  outs = [out.reshape((n, t) + frame) for out in outs]
  return outs[0] if fills is None else tuple(outs)


def neighbour_frames(length: int, m: int, views: int) -> list[int]:
  """The frame indices of an episode of `length` frames that reproject I_m: m itself, then its neighbours
  m-1, m+1, m-2, m+2, ... inside the episode, `views` in all (fewer when the episode is shorter)."""
  if views < 1:
    raise ValueError(f"views={views}: expected at least 1 (I_m itself)")
  out = [m]
  for d in range(1, length):
    for j in (m - d, m + d):
      if 0 <= j < length and len(out) < views:
        out.append(j)
  return out


def reprojected_pivots(demos, plan, plane_z: float = 0.0, fill: np.ndarray | None = None,
                       views: int = 1, fills=None):
  """uint8 [N, 2k, H, W, 3]: each clip's real pivot frame I_m reprojected to the poses a'_1 .. a'_2k of
  plan (corrective.Plan) through the plane z = plane_z, the gripper's pixels (`gripper_mask` over every
  demo frame) kept, the holes inpainted or, with fill [N, 2k, H, W, 3] (a generator's frames of the same
  plan), taken from fill. views > 1 (`filter.reproject_views`): the pixels I_m does not see are taken from the
  demo's frames around m (`neighbour_frames`: seen from their own recorded poses; the nearest camera first)
  before they are holes. The camera and hand-eye transform are the demos' (`shared_camera`: one camera
  per dataset, as the world model assumes). fills: several fills in one pass, a tuple of outputs
  (`reproject_clips`)."""
  camera, hand_eye = shared_camera(demos)
  keep = demos_gripper_mask(demos)
  if views == 1:
    real = rollout.real_frames(demos, plan.episode, plan.pivot)
    return reproject_clips(real, plan.pivot_action, plan.actions, camera, hand_eye, plane_z, keep, fill=fill,
                           fills=fills)
  rows = []
  for e, m in zip(np.asarray(plan.episode), np.asarray(plan.pivot)):
    ep = demos[int(e)]
    idx = neighbour_frames(len(ep["image"]), int(m), views)
    idx += [idx[-1]] * (views - len(idx))  # a short episode: its last neighbour repeated (sees nothing new)
    rows.append(idx)
  idx = np.asarray(rows)
  images = np.stack([np.asarray(demos[int(e)]["image"])[i] for e, i in zip(plan.episode, idx)])
  src = np.stack([frame_actions(np.asarray(demos[int(e)]["pose"])[i], np.asarray(demos[int(e)]["gripper"])[i], None,
                                "pose") for e, i in zip(plan.episode, idx)])
  src[:, 0] = plan.pivot_action  # I_m's own pose as the plan has it (the same numbers)
  return reproject_clips(images, src, plan.actions, camera, hand_eye, plane_z, keep, fill=fill,
                         fills=fills)


def configured_pivots(config, demos, plan, fill: np.ndarray | None = None, fills=None):
  """`reprojected_pivots` with the run's `data.table_plane_z` and `filter.reproject_views` (1 for configs made
  before that key)."""
  return reprojected_pivots(demos, plan, float(config.data.table_plane_z), fill=fill,
                            views=int(config.filter.get("reproject_views", 1)), fills=fills)
