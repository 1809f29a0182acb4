"""Object-level fidelity: where the scene's coloured objects are in generated frames, against the
simulator's frames of the same poses.

PSNR over a 64 px eye-in-hand frame is mostly the checkerboard table; the objects a policy acts on (push:
the bag and the target zone) cover a few hundred pixels of its 4096 and weigh as little in it. Two
generators can be level in PSNR and differ in whether the bag is where it should be, or there at all.

The JAX renderer (sim/render.py) shades a pixel as its geom's albedo times one grey factor (Lambert
ambient + diffuse, and a checker factor on the table and floor only), so the pixel's chromaticity
rgb / (r + g + b) is its geom's albedo's, whatever the lighting. `colour_classes` reads the scene's albedos;
`label_map` gives every pixel the class of the nearest albedo chromaticity (0 where that albedo is not a
*coloured* one: the table, the fingers, the floor, the sky; and where the pixel is too dark for its
chromaticity to mean anything), the same rule for the simulator's frames and for generated ones;
`object_fidelity` compares the two maps class by class:

  iou                  |A ∩ B| / |A ∪ B| of the class's pixels, over the frames where the truth shows the
                       class (at least `min_pixels` pixels)
  missing_fraction     of those frames, the fraction where the generated frame shows fewer than
                       `min_pixels` of it (the object vanished)
  centroid_error_px    distance between the class's pixel centroids, over the frames where both show it
  area_ratio_median    the generated area over the true area, median over the frames where the truth shows it

Per frame index j of the clip and in the mean over all frames. Used by the filter stage's ground truth
(filter.json, per source) and by bench/frame_stats.py.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from wmdagger_jax.sim import tasks  # the registry: imports neither JAX nor MuJoCo

MIN_SATURATION = 0.5   # (max - min) / max of an albedo for it to count as a coloured object
MIN_BRIGHTNESS = 0.08  # a pixel's max channel (0-1) below which its chromaticity is left unclassified


@dataclasses.dataclass(frozen=True)
class ColourClasses:
  """The scene's albedo palette and which of its entries are coloured objects.
  names: the coloured classes' names (class c + 1 of `label_map` is names[c]); palette: float [P, 3]
  every distinct albedo of the scene (rgb 0-1, the sky's included); label: int [P] the class of each
  palette entry (0 = not a coloured object)."""
  names: tuple[str, ...]
  palette: np.ndarray
  label: np.ndarray

  def __post_init__(self):
    if self.palette.ndim != 2 or self.palette.shape[1] != 3 or len(self.label) != len(self.palette):
      raise ValueError(f"palette {self.palette.shape} and label {np.shape(self.label)}: expected [P, 3] and [P]")
    if len(self.label) and (self.label.min() < 0 or self.label.max() > len(self.names)):
      raise ValueError(f"labels {sorted(set(self.label.tolist()))} outside 0..{len(self.names)} ({self.names})")


def saturation(rgb) -> np.ndarray:
  """(max - min) / max of rgb [..., 3] (0 for black)."""
  rgb = np.asarray(rgb, np.float64)
  hi, lo = rgb.max(-1), rgb.min(-1)
  return np.where(hi > 0, (hi - lo) / np.maximum(hi, 1e-12), 0.0)


def chromaticity(rgb, dtype=np.float64) -> np.ndarray:
  """rgb / (r + g + b) of rgb [..., 3] (1/3 each for black), computed in `dtype`."""
  rgb = np.asarray(rgb, dtype)
  s = rgb.sum(-1, keepdims=True)
  return np.where(s > 0, rgb / np.maximum(s, 1e-12), dtype(1.0 / 3.0))


def classes_from_albedos(albedos: dict[str, np.ndarray], background=(0.55, 0.62, 0.72),
                         min_saturation: float = MIN_SATURATION) -> ColourClasses:
  """ColourClasses of {name: albedo rgb [3]} (one entry a geom) plus the sky colour `background`: the
  distinct albedos, the coloured ones (saturation >= min_saturation) numbered 1.. in order of first
  appearance. Equal albedos are one class (the bag's particles p00, p01, ...), named by the one name or
  by the names' common prefix and "*" ("p*")."""
  entries = []  # [rgb, [names]]
  for name, rgb in albedos.items():
    rgb = np.round(np.asarray(rgb, np.float64), 6)
    same = [e for e in entries if np.array_equal(e[0], rgb)]
    if same:
      same[0][1].append(name)
    else:
      entries.append([rgb, [name]])
  bg = np.round(np.asarray(background, np.float64), 6)
  if not any(np.array_equal(e[0], bg) for e in entries):
    entries.append([bg, []])  # the sky: never a class
  label, names = [], []
  for rgb, members in entries:
    if members and saturation(rgb) >= min_saturation:
      names.append(members[0] if len(members) == 1 else os.path.commonprefix(members) + "*")
      label.append(len(names))
    else:
      label.append(0)
  return ColourClasses(tuple(names), np.asarray([e[0] for e in entries], np.float64).reshape(-1, 3),
                       np.asarray(label, np.int64))


def colour_classes(mj_model, min_saturation: float = MIN_SATURATION) -> ColourClasses:
  """ColourClasses of a MuJoCo model's geoms (geom_rgba; a geom without a name is named by its body) and
  the renderer's sky (render.BACKGROUND)."""
  import mujoco  # lazy: MuJoCo only for a sim scene's palette (real-robot runs have none)

  from wmdagger_jax.sim import render  # lazy: render imports MJX, which only a scene's palette needs here
  albedos = {}
  for g in range(mj_model.ngeom):
    name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, g)
    if not name:
      name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_BODY, int(mj_model.geom_bodyid[g])) or f"geom{g}"
    albedos.setdefault(name, np.asarray(mj_model.geom_rgba[g, :3]))
    if not np.array_equal(albedos[name], mj_model.geom_rgba[g, :3]):
      albedos[f"{name}#{g}"] = np.asarray(mj_model.geom_rgba[g, :3])
  return classes_from_albedos(albedos, render.BACKGROUND, min_saturation)


def task_colour_classes(task: str) -> ColourClasses:
  """ColourClasses of the sim task's scene (sim/scenes/<task>.xml)."""
  import mujoco  # lazy: MuJoCo only for a sim task's palette (real-robot runs have none)
  return colour_classes(mujoco.MjModel.from_xml_string(tasks.get_task(task).xml()))


def sim_task_classes(task) -> ColourClasses | None:
  """task_colour_classes of an episode's "task" when it names a sim task; None otherwise (a real robot's
  data: no palette is known)."""
  name = str(task)
  return task_colour_classes(name) if name in tasks.TASKS else None


def label_map(frames, classes: ColourClasses) -> np.ndarray:
  """int8 [..., H, W] of uint8 frames [..., H, W, 3]: each pixel's class by the nearest palette
  chromaticity (0: nearest a palette entry that is no coloured object, or max channel < MIN_BRIGHTNESS).
  Looked up in a table over every 24-bit colour (`lookup_table`), built once a palette."""
  frames = np.asarray(frames)
  if frames.shape[-1:] != (3,) or frames.dtype != np.uint8:
    raise ValueError(f"frames {frames.shape} {frames.dtype}: expected uint8 [..., H, W, 3] rgb")
  lut = lookup_table(classes)
  f = frames.astype(np.int32)
  return lut[(f[..., 0] << 16) | (f[..., 1] << 8) | f[..., 2]]


_LUTS: dict = {}


def lookup_table(classes: ColourClasses) -> np.ndarray:
  """int8 [2**24]: `label_map`'s class of every rgb colour (index r << 16 | g << 8 | b)."""
  key = (classes.palette.tobytes(), classes.label.tobytes())
  if key not in _LUTS:
    pal = chromaticity(classes.palette).astype(np.float32)  # [P, 3]
    lut = np.empty(1 << 24, np.int8)
    v = np.arange(256, dtype=np.float32)
    gb = np.stack(np.meshgrid(v, v, indexing="ij"), -1).reshape(-1, 2)  # [65536, (g, b)]
    bright = MIN_BRIGHTNESS * 255.0
    half_norm = 0.5 * (pal ** 2).sum(-1)
    for r in range(256):  # one red value at a time: [65536, 3] colours
      x = np.concatenate([np.full((len(gb), 1), r, np.float32), gb], -1)
      d = half_norm - chromaticity(x, np.float32) @ pal.T  # |c - p|^2 / 2 less |c|^2 / 2, the same for every p
      lut[r << 16:(r + 1) << 16] = np.where(x.max(-1) >= bright, classes.label[np.argmin(d, -1)], 0)
    _LUTS.clear()  # one palette at a time (16 MB)
    _LUTS[key] = lut
  return _LUTS[key]


def _mask_stats(a: np.ndarray, b: np.ndarray) -> dict:
  """Per image of boolean masks a, b [..., H, W]: their areas, intersection, union and centroids (x, y)
  (nan where a mask is empty)."""
  h, w = a.shape[-2:]
  xs, ys = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
  out = {"area_a": a.sum((-2, -1)), "area_b": b.sum((-2, -1)),
         "inter": (a & b).sum((-2, -1)), "union": (a | b).sum((-2, -1))}
  for name, m in (("a", a), ("b", b)):
    area = out[f"area_{name}"].astype(np.float64)
    den = np.where(area > 0, area, np.nan)  # column / row counts first, then their weighted sums
    out[f"centroid_{name}"] = np.stack([m.sum(-2) @ xs / den, m.sum(-1) @ ys / den], -1)
  return out


def _class_stats(frames, truth, classes: ColourClasses, chunk: int, truth_labels=None) -> dict:
  """{class name: `_mask_stats` of the truth's (a) and the frames' (b) masks of that class, [N, F, ...]}
  of frames and truth (uint8 [N, F, H, W, 3]), labelled `chunk` clips at a time; truth_labels: the
  truth's `label_map` (int8 [N, F, H, W]) when the caller has it (several sources against one truth)."""
  if np.shape(frames) != np.shape(truth) or np.ndim(frames) != 5:
    raise ValueError(f"frames {np.shape(frames)} and truth {np.shape(truth)}: expected one shape [N, F, H, W, 3]")
  if truth_labels is not None and np.shape(truth_labels) != np.shape(truth)[:-1]:
    raise ValueError(f"truth_labels {np.shape(truth_labels)}: expected the truth's label map {np.shape(truth)[:-1]}")
  parts = {c: [] for c in range(1, len(classes.names) + 1)}
  for i in range(0, len(truth), chunk):
    lf = label_map(frames[i:i + chunk], classes)
    lt = label_map(truth[i:i + chunk], classes) if truth_labels is None else truth_labels[i:i + chunk]
    for c in parts:
      parts[c].append(_mask_stats(lt == c, lf == c))
  return {name: {k: np.concatenate([p[k] for p in parts[c]]) for k in parts[c][0]}
          for c, name in enumerate(classes.names, start=1)}


def per_clip_iou(frames, truth, classes: ColourClasses, min_pixels: int = 10, chunk: int = 64,
                 truth_labels=None) -> np.ndarray:
  """float32 [N, C]: each clip's mean IoU of each coloured object (classes.names' order) over the clip's
  frames whose truth shows it (at least `min_pixels`), nan where none does (truth_labels: `_class_stats`')."""
  cols = []
  for st in _class_stats(frames, truth, classes, chunk, truth_labels).values():
    shown = st["area_a"] >= min_pixels
    iou = st["inter"] / np.maximum(st["union"], 1)
    n = shown.sum(1)
    cols.append(np.where(n > 0, (iou * shown).sum(1) / np.maximum(n, 1), np.nan))
  return np.stack(cols, -1).astype(np.float32) if cols else np.zeros((len(truth), 0), np.float32)


def object_fidelity(frames, truth, classes: ColourClasses, min_pixels: int = 10, chunk: int = 64,
                    truth_labels=None) -> dict:
  """{class name: the module docstring's figures} of frames against truth (uint8 [N, F, H, W, 3], F
  frames of a clip; either may be a broadcast view), each as "<figure>_per_frame" [F] (None where no
  frame of that index shows the class) and over all frames; plus "frames_with_object" (how many (clip,
  frame) pairs show it). Computed `chunk` clips at a time (truth_labels: `_class_stats`')."""
  out = {}
  for name, st in _class_stats(frames, truth, classes, chunk, truth_labels).items():
    shown = st["area_a"] >= min_pixels
    iou = st["inter"] / np.maximum(st["union"], 1)
    gone = shown & (st["area_b"] < min_pixels)
    both = shown & ~gone
    err = np.linalg.norm(st["centroid_a"] - st["centroid_b"], axis=-1)
    ratio = st["area_b"] / np.maximum(st["area_a"], 1)

    def per_frame(v, m):
      return [round(float(v[:, j][m[:, j]].mean()), 4) if m[:, j].any() else None for j in range(v.shape[1])]

    def overall(v, m, f=np.mean):
      return round(float(f(v[m])), 4) if m.any() else None

    out[name] = {"frames_with_object": int(shown.sum()),
                 "iou_per_frame": per_frame(iou, shown), "iou": overall(iou, shown),
                 "missing_fraction_per_frame": per_frame(gone.astype(float), shown),
                 "missing_fraction": overall(gone.astype(float), shown),
                 "centroid_error_px_per_frame": per_frame(err, both), "centroid_error_px": overall(err, both),
                 "centroid_error_px_median": overall(err, both, np.median),
                 "area_ratio_median": overall(ratio, shown, np.median)}
  return out
