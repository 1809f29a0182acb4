"""The Colab-style notebooks of notebooks/: committed clean, and executed top to bottom (slow).

Each notebook runs with nbclient on the `python3` kernel in a fresh temporary directory (its run
directories land there), with WMDAGGER_SOURCE pointing at this checkout (the install cell finds the
package installed and installs nothing). What a notebook produced is then checked against independent
references: files it wrote (report.json against the per-episode flags and the Wilson formula), its
outputs (the figures and videos it displayed), and, through a check cell appended to the executed copy
and run in the same kernel, the arrays it computed (numpy / scipy / zarr recomputations).

Measured on the shared 2-core machine: each notebook takes several minutes (MJX and XLA compiles on
CPU dominate), so every execution test is `slow`.

The install cell itself runs in the default suite the way Colab runs it (`test_colab_install_cell`): in
a fresh virtual environment where wmdagger_jax is not installed, from a directory holding a clone named
`wmdagger_jax` (which Python imports as an empty namespace package), through IPython; then
`wmdagger_jax.sim` and the packaged configs are imported in the same process. To keep it fast (~20 s)
the new venv sees this environment's site-packages through a .pth file, so pip finds every dependency
already satisfied and installs only wmdagger_jax (built from the clone, non-editable); this
environment's own editable wmdagger_jax stays invisible there (its import hook is a .pth file of this
environment, which a path added by a .pth line does not run). What it does not test is downloading the
dependencies: the README's test command does that on every CI run, with constraints.txt.
"""

import json
import math
import os
import pathlib
import shutil
import subprocess
import sys
import venv

import nbformat
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
EXPECTED = ("01_quickstart.ipynb", "02_world_model.ipynb", "03_bring_your_own_data.ipynb")


def _code_cells(nb):
  return [c for c in nb.cells if c.cell_type == "code"]


@pytest.mark.parametrize("name", EXPECTED)
def test_committed_notebook_is_clean(name):
  """nbformat 4, valid, no outputs, no execution counts, the python3 kernel, an install cell first."""
  path = NB_DIR / name
  nb = nbformat.read(path, as_version=4)
  nbformat.validate(nb)
  assert nb.nbformat == 4
  assert nb.metadata["kernelspec"]["name"] == "python3"
  for i, c in enumerate(nb.cells):
    if c.cell_type == "code":
      assert c.outputs == [], f"{name}: code cell {i} has outputs"
      assert c.execution_count is None, f"{name}: code cell {i} has execution_count {c.execution_count}"
    assert "attachments" not in c or not c.attachments, f"{name}: cell {i} has attachments"
  first = _code_cells(nb)[0].source
  assert 'find_spec("wmdagger_jax.sim")' in first and '"-m", "pip", "install"' in first and "-e" not in first.split()
  assert nb.metadata["accelerator"] == "GPU" and "colab" in nb.metadata  # Colab opens it on a GPU runtime
  intro = nb.cells[0].source
  assert nb.cells[0].cell_type == "markdown" and "Runtime" in intro and "CPU" in intro and "GPU" in intro
  # one install cell for all: the same code but for the extras
  ref = _code_cells(nbformat.read(NB_DIR / EXPECTED[0], as_version=4))[0].source
  strip = lambda src: [ln for ln in src.splitlines() if not ln.startswith("EXTRAS = ")]
  assert strip(first) == strip(ref)


def test_no_other_notebooks_uncleaned():
  """Every notebook in notebooks/ is one of the tested ones (a new one needs its test)."""
  assert sorted(p.name for p in NB_DIR.glob("*.ipynb")) == sorted(EXPECTED)


COLAB_RUN = r'''
import importlib.util, json, pathlib, sys, time
from IPython.core.interactiveshell import InteractiveShell
spec = importlib.util.find_spec("wmdagger_jax")
trap = spec is not None and spec.origin is None  # the clone's folder: a namespace package, no __init__
shell = InteractiveShell.instance()
cell = pathlib.Path(sys.argv[1]).read_text()
t0 = time.time()
shell.run_cell(cell).raise_error()
first = time.time() - t0
t0 = time.time()
shell.run_cell(cell).raise_error()  # the guard: installed now, nothing to do
again = time.time() - t0
import wmdagger_jax, wmdagger_jax.sim
from wmdagger_jax import configs
print(json.dumps({"trap": trap, "file": wmdagger_jax.__file__, "sim": wmdagger_jax.sim.__file__,
                  "push": configs.load("push:tiny").sim.task, "first_s": first, "again_s": again,
                  "configs_dir": str(configs.DIR)}))
'''


def _copy_checkout(dest: pathlib.Path) -> None:
  """The working tree as a clone would have it (no venv, caches, build outputs or run directories)."""
  shutil.copytree(ROOT, dest, ignore=shutil.ignore_patterns(
      ".git", ".venv*", "__pycache__", "*.egg-info", "build", "dist", "runs", "workdirs", ".pytest_cache",
      ".ipynb_checkpoints", "bench"))


def test_colab_install_cell(tmp_path):
  """The install cell of the notebooks, run as on Colab: `!git clone URL wmdagger_jax` made the folder
  ./wmdagger_jax, the package is not installed, the cell installs it (non-editable) from the clone
  it finds there and `import wmdagger_jax.sim` works in the same process, without a restart."""
  content = tmp_path / "content"  # Colab's working directory
  _copy_checkout(content / "wmdagger_jax")
  env_dir = tmp_path / "venv"
  venv.EnvBuilder(with_pip=False).create(env_dir)
  site = next((env_dir / "lib").glob("python3*/site-packages"))
  here = [p for p in sys.path if p.endswith("site-packages") and pathlib.Path(p).is_dir()]
  (site / "_outer_env.pth").write_text("\n".join(here) + "\n")  # dependencies and pip, not wmdagger_jax
  cell = tmp_path / "install_cell.py"
  cell.write_text(_code_cells(nbformat.read(NB_DIR / EXPECTED[0], as_version=4))[0].source)
  env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "WMDAGGER_SOURCE", "VIRTUAL_ENV")}
  env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
  py = env_dir / "bin" / "python"
  probe = subprocess.run([str(py), "-c", "import wmdagger_jax.sim"], cwd=tmp_path, env=env, capture_output=True, text=True)
  assert probe.returncode != 0, "wmdagger_jax must not be importable in the new venv before the cell runs"
  r = subprocess.run([str(py), "-c", COLAB_RUN, str(cell)], cwd=content, env=env, capture_output=True, text=True,
                     timeout=600)
  assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
  out = json.loads(r.stdout.strip().splitlines()[-1])
  assert out["trap"], "the clone's folder should have been importable as a namespace package"
  assert pathlib.Path(out["file"]).is_relative_to(site), out["file"]  # installed into the new venv
  assert pathlib.Path(out["configs_dir"]).is_relative_to(site) and out["push"] == "push"
  assert "installing wmdagger_jax @ file://" in r.stdout and "wmdagger_jax is installed: nothing to do" in r.stdout
  assert out["again_s"] < 5  # the second run installs nothing
  assert "Failed to import warp" not in r.stdout + r.stderr


# ------------------------------------------------------------------------------------------ execution


def execute(name, cwd, monkeypatch, check_cell: str | None = None):
  """Runs notebooks/<name> in cwd (and check_cell after it, in the same kernel); returns the executed
  notebook. A failing cell raises nbclient's CellExecutionError with the cell's traceback."""
  from nbclient import NotebookClient
  nb = nbformat.read(NB_DIR / name, as_version=4)
  if check_cell:
    nb.cells.append(nbformat.v4.new_code_cell(check_cell))
  monkeypatch.setenv("WMDAGGER_SOURCE", str(ROOT))
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  client = NotebookClient(nb, timeout=1500, kernel_name="python3", resources={"metadata": {"path": str(cwd)}})
  client.execute()
  return nb


def outputs_of(nb, marker: str) -> list:
  """Outputs of the code cell whose source contains `marker` (exactly one)."""
  cells = [c for c in _code_cells(nb) if marker in c.source]
  assert len(cells) == 1, f"{len(cells)} cells contain {marker!r}"
  return cells[0].outputs


def has_mime(outputs, mime: str) -> bool:
  return any(mime in o.get("data", {}) for o in outputs if o.get("output_type") in ("display_data", "execute_result"))


def wilson(k: int, n: int, z: float = 1.959963984540054):
  """Wilson score interval, written out (independent of wmdagger_jax.stats)."""
  p = k / n
  centre = (p + z * z / (2 * n)) / (1 + z * z / n)
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
  return max(0.0, centre - half), min(1.0, centre + half)


@pytest.mark.slow
def test_quickstart_notebook(tmp_path, monkeypatch):
  nb = execute("01_quickstart.ipynb", tmp_path, monkeypatch)
  wd = tmp_path / "runs" / "quickstart_tiny_fast"
  for stage in ("collect", "tokenizer", "world_model", "synthesize", "filter", "policy", "evaluate", "report"):
    assert (wd / stage / "_stage.json").exists(), f"stage {stage} did not complete"
  rep = json.loads((wd / "report.json").read_text())
  results = json.loads((wd / "evaluate" / "results.json").read_text())
  assert set(rep["methods"]) == {"bc", "wm_dagger"}
  for m, e in rep["methods"].items():
    flags = results["methods"][m]["success"]
    assert len(flags) == e["n_episodes"] == 8
    assert e["successes"] == sum(flags) and 0.0 <= e["success_rate"] <= 1.0
    assert e["success_rate"] == pytest.approx(sum(flags) / 8)
    assert e["ci95"] == pytest.approx(list(wilson(sum(flags), 8)), abs=1e-9)
  assert rep["methods"]["wm_dagger"]["train"]["virtual"] == json.loads(
      (wd / "filter" / "_stage.json").read_text())["summary"]["num_virtual_episodes"]
  # what the notebook showed: the demo and rollout GIFs, the report table, the loss curves
  assert has_mime(outputs_of(nb, 'run_stages("collect")'), "image/gif")
  shown = outputs_of(nb, "display(Markdown(")
  md = [o["data"]["text/markdown"] for o in shown if "text/markdown" in o.get("data", {})]
  assert md and "| Standard BC |" in md[0] and "| WM-DAgger (ours) |" in md[0]
  text = "".join(o.get("text", "") for o in shown if o.get("output_type") == "stream")
  assert f"success {rep['methods']['bc']['successes']}/8" in text
  assert has_mime(outputs_of(nb, 'videos = report["videos"]'), "image/gif")
  assert has_mime(outputs_of(nb, "metrics.jsonl"), "image/png")


CHECK_02 = r'''
from scipy.spatial.transform import Rotation
# ray maps: ΔO of "right 5 cm" is the camera's x axis times 5 cm, in the world frame; ΔD of a translation is 0
R_ee = Rotation.from_quat(np.asarray(anchor[3:7], np.float64), scalar_first=True).as_matrix()
R_ref = R_ee @ np.asarray(hand_eye, np.float64)[:3, :3]
np.testing.assert_allclose(maps["right 5 cm"][-1, ..., :3], np.broadcast_to(R_ref[:, 0] * 0.05, (camera.height, camera.width, 3)), atol=1e-5)
assert np.abs(maps["right 5 cm"][..., 3:6]).max() == 0 and np.abs(maps["roll 30 deg"][-1, ..., 3:6]).max() > 0.1
np.testing.assert_allclose(maps["toggle gripper"][-1, ..., 6], 1.0 - anchor[7])
# six motions: the simulator's tool moved along the camera axes (within 1 cm, workspace limits applied)
assert true_frames.shape == pred_frames.shape == (6, L) + demos[0]["image"].shape[1:]
assert pred_frames.dtype == true_frames.dtype == np.uint8
target = np.clip(anchor[:3] + np.stack([sign * L * step * R_ref[:, axis] for axis, sign in axes_cam]),
                 env.workspace[0], env.workspace[1])
moved = np.asarray(true["pose"])[:, -1, :3]
assert np.abs(moved - target).max() < 0.01, (moved, target)
finals = true_frames[:, -1].astype(np.float64)
assert min(np.abs(finals[i] - finals[j]).mean() for i in range(6) for j in range(i)) > 0.5  # six different views
# PSNR per step, written out
mse = ((pred_frames.astype(np.float64) - true_frames) ** 2).mean(axis=(2, 3, 4))
np.testing.assert_allclose(psnr_model, (10 * np.log10(255.0 ** 2 / mse)).mean(0), rtol=1e-9)
assert psnr_model.shape == (L,) and np.all((psnr_model > 3) & (psnr_model < 60))
print("CHECK_OK")
'''


@pytest.mark.slow
def test_world_model_notebook_trains_its_own_model(tmp_path, monkeypatch):
  """Run alone (no quickstart run directory): the notebook trains the short world model itself."""
  nb = execute("02_world_model.ipynb", tmp_path, monkeypatch, CHECK_02)
  wd = tmp_path / "runs" / "quickstart_tiny_fast"
  assert (wd / "world_model" / "_stage.json").exists() and not (wd / "synthesize").exists()
  assert has_mime(outputs_of(nb, "maps = {k:"), "image/png")  # the ray maps
  assert has_mime(outputs_of(nb, "env.replay_from"), "image/png")  # the six-direction figure
  fid = outputs_of(nb, "psnr_model = ")
  assert has_mime(fid, "image/png")
  lines = [ln for o in fid if o.get("output_type") == "stream" for ln in o["text"].splitlines() if ln.startswith("step")]
  assert len(lines) == 8
  assert "CHECK_OK" in "".join(o.get("text", "") for o in nb.cells[-1].outputs)


CHECK_03 = r'''
import zarr
from scipy.spatial.transform import Rotation
from wmdagger_jax.data.episodes import episodes_equal
store = zarr.storage.ZipStore(str(UMI_ZIP), mode="r")
root = zarr.open_group(store=store, mode="r")
ends = root["meta/episode_ends"][:]
pos, rotvec = root["data/robot0_eef_pos"][:], root["data/robot0_eef_rot_axis_angle"][:]
width, rgb = root["data/robot0_gripper_width"][:, 0], root["data/camera0_rgb"][:]
store.close()
assert ends.tolist() == [40, 80, 120, 160] and len(episodes) == 4
assert all(episodes_equal(a, b) for a, b in zip(episodes, umi.read_umi(str(UMI_ZIP), INTRINSICS, task="reach")))
flat = {k: np.concatenate([e[k] for e in episodes]) for k in ("image", "pose", "gripper")}
np.testing.assert_array_equal(flat["image"], rgb)  # lossless JPEG-XL
np.testing.assert_array_equal(flat["pose"][:, :3], pos)
np.testing.assert_allclose(Rotation.from_quat(flat["pose"][:, 3:7], scalar_first=True).as_matrix(),
                           Rotation.from_rotvec(rotvec.astype(np.float64)).as_matrix(), atol=1e-5)
np.testing.assert_allclose(flat["gripper"], width / width.max(), rtol=1e-6)
# aggregation: the plan, the rolled-out clips, the filter's choice and D_virtual agree
k = config.synthesis.deviation_steps
assert frames.shape == (config.synthesis.num_samples, 2 * k, H, W, 3) and frames.dtype == np.uint8
assert len(d_virtual) == int(keep.sum()) == filt["num_kept"] > 0
np.testing.assert_array_equal(keep, sim >= np.mean(np.asarray(sim, np.float64)))  # the "mean" threshold
for v in d_virtual:
  r = v["meta"]["clip"]
  assert keep[r] and v["source"] == "virtual"
  np.testing.assert_array_equal(v["image"][:k], frames[r, k:])  # the recovery phase
  np.testing.assert_allclose(v["pose"][k - 1], plan.pivot_action[r, :7], atol=1e-6)  # back at the pivot
print("CHECK_OK")
'''


@pytest.mark.slow
def test_bring_your_own_data_notebook(tmp_path, monkeypatch):
  nb = execute("03_bring_your_own_data.ipynb", tmp_path, monkeypatch, CHECK_03)
  out = tmp_path / "runs" / "byod"
  assert (out / "dataset.zarr.zip").exists() and (out / "rlds" / "round_000").is_dir()
  assert (out / "filter" / "d_virtual").is_dir()
  assert has_mime(outputs_of(nb, "np.linspace(0, len(ep[\"image\"]) - 1, 4)"), "image/png")
  assert has_mime(outputs_of(nb, "show = [int(np.argmax(sim))"), "image/png")
  assert "CHECK_OK" in "".join(o.get("text", "") for o in nb.cells[-1].outputs)
