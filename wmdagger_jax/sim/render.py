"""Eye-in-hand rendering in JAX: one `mjx.ray` per pixel, Lambert shading, procedural texture.

Runs inside the same jitted program as the physics (docs/simulation.md). Geometry follows OpenCV's camera
convention (x right, y down, z forward) and pixel centres at (u + 0.5, v + 0.5), as
`wmdagger_jax.geometry.pixel_rays`, so `geometry.action2image` of the sim is exact.

Shading: colour = albedo * texture * (ambient + diffuse * |n . d|) with a headlight along the ray d
(the scene XML sets the same headlight for `mujoco.Renderer`, specular 0). Normals are analytic in the
hit geom's local frame (plane, sphere, capsule, box, ellipsoid); `mjx.ray` does not see cylinders or
height fields, so the scenes use none. Textured geoms (table, floor) get a checkerboard of
`checker_size` metres in world x/y so camera motion is visible.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wmdagger_jax.sim.mujoco_import import mjx

FAR = 10.0  # metres reported as depth where a ray hits nothing
BACKGROUND = (0.55, 0.62, 0.72)


def intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
  """Pinhole K [3, 3] of a MuJoCo camera with vertical field of view `fovy_deg` (square pixels)."""
  f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
  return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], np.float64)


def camera_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
  """Unit rays float32 [H, W, 3] in the OpenCV camera frame through pixel centres."""
  u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  x = (u - K[0, 2]) / K[0, 0]
  y = (v - K[1, 2]) / K[1, 1]
  d = np.stack([x, y, np.ones_like(x)], -1)
  return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class RenderSpec:
  """Static (numpy) description of what the renderer draws; built once per model."""
  rays: np.ndarray           # [H*W, 3] unit rays, OpenCV camera frame
  geom_rgb: np.ndarray       # [ngeom, 3] albedo in [0, 1]
  textured: np.ndarray       # [ngeom] bool, checkerboard applied
  geom_type: np.ndarray      # [ngeom] mjtGeom
  bodyexclude: tuple         # body ids the rays ignore (e.g. the gripper palm the camera sits in)
  height: int
  width: int
  checker_size: float = 0.04
  ambient: float = 0.35
  diffuse: float = 0.65


def make_spec(mj_model: mujoco.MjModel, K: np.ndarray, height: int, width: int, *,
              textured_geoms=("table", "floor"), bodyexclude=()) -> RenderSpec:
  textured = np.zeros(mj_model.ngeom, bool)
  for name in textured_geoms:
    gid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if gid >= 0:
      textured[gid] = True
  return RenderSpec(rays=camera_rays(K, height, width).reshape(-1, 3),
                    geom_rgb=np.asarray(mj_model.geom_rgba[:, :3], np.float32), textured=textured,
                    geom_type=np.asarray(mj_model.geom_type), bodyexclude=tuple(bodyexclude),
                    height=height, width=width)


def _normal_local(p, size, gtype):
  """Outward unit normal [3] at local hit point p [3] of a geom of type gtype (traced int)."""
  plane = jnp.array([0.0, 0.0, 1.0])
  sphere = p
  capsule = p - jnp.array([0.0, 0.0, 1.0]) * jnp.clip(p[2], -size[1], size[1])
  ell = p / jnp.maximum(size, 1e-6) ** 2
  r = jnp.abs(p) / jnp.maximum(size, 1e-6)
  axis = jnp.argmax(r)
  box = jax.nn.one_hot(axis, 3) * jnp.sign(p[axis])
  n = jnp.select([gtype == mujoco.mjtGeom.mjGEOM_PLANE, gtype == mujoco.mjtGeom.mjGEOM_SPHERE,
                  gtype == mujoco.mjtGeom.mjGEOM_CAPSULE, gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                  gtype == mujoco.mjtGeom.mjGEOM_BOX], [plane, sphere, capsule, ell, box], plane)
  return n / jnp.maximum(jnp.linalg.norm(n), 1e-9)


def render(m: mjx.Model, d: mjx.Data, spec: RenderSpec, cam_pos, cam_rot, *, rgb=True, depth=True,
           segmentation=False) -> dict:
  """Renders one camera view. Geometry comes from `d.geom_xpos/geom_xmat` (run kinematics first).

  cam_pos [3] metres (world), cam_rot [3, 3] world-from-camera rotation in the OpenCV convention.
  Returns a dict with "rgb" uint8 [H, W, 3], "depth" float32 [H, W] (planar, metres, FAR on a
  miss) and "segmentation" int32 [H, W] (geom id, -1 on a miss), as requested.
  """
  rays_cam = jnp.asarray(spec.rays)
  dirs = rays_cam @ cam_rot.T  # [N, 3] world
  dist, gid = jax.vmap(lambda v: mjx.ray(m, d, cam_pos, v, bodyexclude=spec.bodyexclude))(dirs)
  hit = dist >= 0
  out = {}
  H, W = spec.height, spec.width
  if depth:
    out["depth"] = jnp.where(hit, dist * rays_cam[:, 2], FAR).reshape(H, W).astype(jnp.float32)
  if segmentation:
    out["segmentation"] = gid.reshape(H, W).astype(jnp.int32)
  if rgb:
    g = jnp.maximum(gid, 0)
    pw = cam_pos + dist[:, None] * dirs  # [N, 3] world hit points
    xmat = d.geom_xmat[g]
    pl = jnp.einsum("nji,nj->ni", xmat, pw - d.geom_xpos[g])
    size = jnp.asarray(m.geom_size)[g]
    gtype = jnp.asarray(spec.geom_type)[g]
    nl = jax.vmap(_normal_local)(pl, size, gtype)
    nw = jnp.einsum("nij,nj->ni", xmat, nl)
    lam = spec.ambient + spec.diffuse * jnp.abs(jnp.sum(nw * dirs, -1))
    cell = jnp.floor(pw[:, 0] / spec.checker_size) + jnp.floor(pw[:, 1] / spec.checker_size)
    checker = jnp.mod(cell, 2.0)
    tex = jnp.where(jnp.asarray(spec.textured)[g], 1.0 - 0.22 * checker, 1.0)
    col = jnp.asarray(spec.geom_rgb)[g] * (lam * tex)[:, None]
    col = jnp.where(hit[:, None], col, jnp.asarray(BACKGROUND))
    out["rgb"] = jnp.clip(jnp.round(col * 255.0), 0, 255).astype(jnp.uint8).reshape(H, W, 3)
  return out
