"""aggregation/objects.py: the palette and its classes from a scene, the per-pixel class against a
brute-force nearest-chromaticity loop, and the per-object figures of drawn, shaded shapes against
OpenCV's moments and a pixel count. (The class map of a rendered scene against the renderer's own
segmentation: tests/sim/test_env.py.)"""

import cv2
import numpy as np
import pytest
from object_cases import BAG, FINGER, TABLE, ZONE, push_like  # tests/helpers/

from wmdagger_jax.aggregation import objects


def test_classes_are_the_coloured_albedos_equal_ones_merged_and_named_by_their_prefix():
  c = push_like()
  assert c.names == ("zone", "p*")
  assert len(c.palette) == 5  # table, zone, bag, fingers, the sky
  np.testing.assert_array_equal(c.label, [0, 1, 2, 0, 0])
  with pytest.raises(ValueError, match="outside"):
    objects.ColourClasses(("a",), np.zeros((2, 3)), np.array([0, 2]))


def test_push_scene_has_the_bag_and_the_target_zone():
  c = objects.task_colour_classes("push")
  assert set(c.names) == {"target_zone", "p*"}


def test_label_map_is_the_nearest_palette_chromaticity_by_brute_force():
  c = push_like()
  rng = np.random.default_rng(0)
  px = rng.integers(0, 256, (4000, 3), dtype=np.uint8)
  got = objects.label_map(px.reshape(40, 100, 3), c).reshape(-1)
  pal = [np.asarray(p, float) / sum(p) for p in c.palette]
  agree = 0
  for i, (r, g, b) in enumerate(px.astype(float)):
    if max(r, g, b) / 255.0 < objects.MIN_BRIGHTNESS:
      want = 0
    else:
      x = np.array([r, g, b]) / (r + g + b)
      d = [float(((x - p) ** 2).sum()) for p in pal]
      order = np.argsort(d)
      if d[order[1]] - d[order[0]] < 1e-6:  # a tie within float32's reach: either answer
        agree += 1
        continue
      want = c.label[order[0]]
    agree += int(got[i] == want)
  assert agree == len(px)


def test_label_map_ignores_the_grey_shading_and_refuses_non_uint8():
  c = push_like()
  for albedo, want in ((BAG, 2), (ZONE, 1), (TABLE, 0), (FINGER, 0)):
    for shade in (0.35, 0.6, 0.78, 1.0):  # ambient only .. full diffuse, times the checker's 0.78
      px = np.round(np.asarray(albedo) * shade * 255).astype(np.uint8)
      assert objects.label_map(px[None, None], c)[0, 0] == want, (albedo, shade)
  with pytest.raises(ValueError, match="uint8"):
    objects.label_map(np.zeros((2, 2, 3), np.float32), c)


def _scene(bag_centre, zone_top_left, size=48, shade=0.8):
  """uint8 [size, size, 3]: a table, a zone rectangle and a bag disc, shaded by one grey factor."""
  img = np.empty((size, size, 3), np.float64)
  img[:] = TABLE
  x, y = zone_top_left
  if x is not None:
    cv2.rectangle(img, (x, y), (x + 11, y + 7), ZONE, -1)
  if bag_centre is not None:
    cv2.circle(img, bag_centre, 6, BAG, -1)
  return np.round(img * shade * 255).astype(np.uint8)


def _mask(img, albedo, shade=0.8):
  return (img == np.round(np.asarray(albedo) * shade * 255).astype(np.uint8)).all(-1)


def test_object_fidelity_against_moments_and_pixel_counts():
  truth = np.stack([np.stack([_scene((20, 20), (5, 30)), _scene((24, 22), (8, 30))]),
                    np.stack([_scene((30, 12), (30, 5)), _scene((31, 14), (30, 6))])])
  frames = np.stack([np.stack([_scene((23, 21), (5, 31)), _scene((24, 22), (None, None))]),
                     np.stack([_scene(None, (29, 5)), _scene((36, 18), (30, 6))])])
  got = objects.object_fidelity(frames, truth, push_like(), min_pixels=10)
  for name, albedo in (("p*", BAG), ("zone", ZONE)):
    ious, errs, missing, ratios = {}, {}, {}, {}
    for i in range(2):
      for j in range(2):
        a, b = _mask(truth[i, j], albedo), _mask(frames[i, j], albedo)
        ious[i, j] = (a & b).sum() / (a | b).sum()
        missing[i, j] = b.sum() < 10
        ratios[i, j] = b.sum() / a.sum()
        if not missing[i, j]:
          ma, mb = cv2.moments(a.astype(np.uint8), True), cv2.moments(b.astype(np.uint8), True)
          errs[i, j] = np.hypot(ma["m10"] / ma["m00"] - mb["m10"] / mb["m00"], ma["m01"] / ma["m00"] - mb["m01"] / mb["m00"])
    g = got[name]
    assert g["frames_with_object"] == 4
    assert g["iou"] == pytest.approx(np.mean(list(ious.values())), abs=1e-4)
    assert g["iou_per_frame"] == pytest.approx([np.mean([ious[0, j], ious[1, j]]) for j in range(2)], abs=1e-4)
    assert g["missing_fraction"] == pytest.approx(np.mean(list(missing.values())))
    assert g["centroid_error_px"] == pytest.approx(np.mean(list(errs.values())), abs=1e-4)
    assert g["area_ratio_median"] == pytest.approx(np.median(list(ratios.values())), abs=1e-4)
  assert got["p*"]["missing_fraction"] == 0.25 and got["zone"]["missing_fraction"] == 0.25
  # chunking does not change the figures; a frame count that differs from the truth's is refused
  assert objects.object_fidelity(frames, truth, push_like(), chunk=1) == got
  with pytest.raises(ValueError, match="one shape"):
    objects.object_fidelity(frames[:, :1], truth, push_like())
  # the truth's labels passed in (one labelling for several sources) give the same figures
  labels = objects.label_map(truth, push_like())
  assert objects.object_fidelity(frames, truth, push_like(), truth_labels=labels) == got
  np.testing.assert_array_equal(objects.per_clip_iou(frames, truth, push_like(), truth_labels=labels),
                                objects.per_clip_iou(frames, truth, push_like()))
  with pytest.raises(ValueError, match="truth_labels"):
    objects.object_fidelity(frames, truth, push_like(), truth_labels=labels[:, :1])


def test_an_object_the_truth_never_shows_has_no_figures():
  truth = _scene((20, 20), (None, None))[None, None]
  got = objects.object_fidelity(truth, truth, push_like())
  assert got["zone"]["frames_with_object"] == 0 and got["zone"]["iou"] is None
  assert got["zone"]["iou_per_frame"] == [None]
  assert got["p*"]["iou"] == 1.0 and got["p*"]["centroid_error_px"] == 0.0


def test_fidelity_sources_and_the_report_carry_each_sources_objects_of_its_recovery_frames():
  """aggregation/fidelity: with the scene's classes every source (and recovery_fidelity) holds
  object_fidelity of frames k+1..2k; report.objects_table has a row per source with its IoU and lost
  fraction; runs before objects existed give no table."""
  from wmdagger_jax import report
  from wmdagger_jax.aggregation import fidelity
  c = push_like()
  true = np.stack([np.stack([_scene((20 + j, 20), (5, 30 + j)) for j in range(4)]),
                   np.stack([_scene((30, 12 + j), (30, 5)) for j in range(4)])])
  frames = np.stack([np.stack([_scene((22 + j, 21), (None, None)) for j in range(4)]),
                     np.stack([_scene((31, 12 + j), (30, 6)) for j in range(4)])])
  pivots = true[:, -1]
  src = fidelity.fidelity_sources(frames, true, pivots, classes=c)
  assert src["world_model"]["objects"] == objects.object_fidelity(frames[:, 2:], true[:, 2:], c)
  copies = np.broadcast_to(pivots[:, None], true.shape)
  assert src["copy_pivot"]["objects"] == objects.object_fidelity(copies[:, 2:], true[:, 2:], c)
  assert fidelity.recovery_fidelity(frames, true, pivots, c)["objects"] == src["world_model"]["objects"]
  assert "objects" not in fidelity.fidelity_sources(frames, true, pivots)["world_model"]
  lines = report.objects_table(src)
  wm = src["world_model"]["objects"]
  row = next(line for line in lines if line.startswith(f"| {report.FIDELITY_LABELS['world_model']} |"))
  assert f"{wm['zone']['iou']:.3f} | {wm['zone']['missing_fraction']:.3f}" in row
  assert wm["zone"]["missing_fraction"] == 0.5  # the first clip's zone is gone from every frame
  assert report.objects_table({"world_model": {"psnr_per_frame": [1.0]}}) == []


def test_per_clip_iou_is_each_clips_mean_over_the_frames_that_show_the_object():
  """per_clip_iou [N, C] against pixel counts: clip 0's zone is shown in both frames, clip 1's bag in one
  (its mean is that frame's IoU), a clip that never shows the zone gets nan; fidelity.per_clip puts it
  in filter.npz's arrays beside the object names."""
  from wmdagger_jax.aggregation import fidelity
  c = push_like()
  truth = np.stack([np.stack([_scene((20, 20), (5, 30)), _scene((24, 22), (8, 30))]),
                    np.stack([_scene((30, 12), (None, None)), _scene(None, (None, None))])])
  frames = np.stack([np.stack([_scene((23, 21), (5, 31)), _scene((24, 22), (9, 30))]),
                     np.stack([_scene((33, 12), (None, None)), _scene((30, 30), (None, None))])])
  got = objects.per_clip_iou(frames, truth, c)
  assert got.shape == (2, 2) and got.dtype == np.float32

  def iou(i, j, albedo):
    a, b = _mask(truth[i, j], albedo), _mask(frames[i, j], albedo)
    return (a & b).sum() / (a | b).sum()

  np.testing.assert_allclose(got[0], [np.mean([iou(0, j, ZONE) for j in range(2)]),
                                      np.mean([iou(0, j, BAG) for j in range(2)])], atol=1e-6)
  assert np.isnan(got[1, 0]) and got[1, 1] == pytest.approx(iou(1, 0, BAG))
  two_k = np.concatenate([truth, truth], 1), np.concatenate([truth, frames], 1)
  arrays = fidelity.per_clip(two_k[1], two_k[0], c)
  np.testing.assert_array_equal(arrays["true_recovery_object_iou"], got)
  assert list(arrays["object_names"]) == ["zone", "p*"]
  assert "object_names" not in fidelity.per_clip(two_k[1], two_k[0])
