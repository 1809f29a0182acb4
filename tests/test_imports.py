"""The package's import structure, read from its source (AST, nothing imported): the library below, the
stages on top, the entry points above them.

- Every module is on a floor (FLOORS); a module-level import of the package goes to the same floor or
  a lower one, never up; nothing outside `stages/` imports a stage (the pipeline finds them by name).
- The module-level imports of the package form no circle.
- An import of the package inside a function says why (a comment on its line or the line above): the entry point's
  deferral of JAX, the method registry's builders (the registry is read by the JAX-free config and
  command line).
Relative imports (`from ..x import y`) are resolved and checked like absolute ones; a last test runs the
checks on a small package with one violation of each kind, so a check that stopped seeing them fails.
"""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "wmdagger_jax"

# Lowest first. The first matching prefix of a module's dotted name (after "wmdagger_jax.") names its floor.
FLOORS = (
    ("foundation", ("geometry", "flow", "stats", "workdir", "video", "parallel", "metrics", "plots", "paper", "profiling")),
    ("domain", ("data", "models", "sim", "methods", "config", "configs", "pipeline")),
    ("library", ("training", "aggregation")),
    ("run directory", ("rundir", "baselines", "report")),
    ("stages", ("stages",)),
    ("entry points", ("sweep", "cli", "train", "bench")),
)


def _module_name(path: pathlib.Path, root: pathlib.Path = ROOT) -> str:
  rel = path.relative_to(root).with_suffix("")
  parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
  return ".".join(parts)


def floor_of(module: str) -> int:
  short = module.removeprefix("wmdagger_jax").lstrip(".")
  if not short:
    return 0
  for i, (_, prefixes) in enumerate(FLOORS):
    if short.split(".")[0] in prefixes:
      return i
  raise AssertionError(f"{module} is on no floor of tests/test_imports.py: add it to FLOORS")


def _is_module(root: pathlib.Path, dotted: str) -> bool:
  base = root / pathlib.Path(*dotted.split("."))
  return base.with_suffix(".py").exists() or (base / "__init__.py").exists()


def _targets(node: ast.AST, module: str, is_package: bool, root: pathlib.Path = ROOT) -> list[str]:
  """The package modules an import statement names (`from wmdagger_jax.x import y` names x.y when y
  is a module of the package, else x); relative imports (`from ..x import y`) are resolved first."""
  if isinstance(node, ast.Import):
    return [a.name for a in node.names if a.name.split(".")[0] == "wmdagger_jax"]
  if not isinstance(node, ast.ImportFrom):
    return []
  base = node.module or ""
  if node.level:  # relative to this module's package
    pkg = module.split(".") if is_package else module.split(".")[:-1]
    pkg = pkg[:len(pkg) - (node.level - 1)]
    base = ".".join(pkg + ([base] if base else []))
  if base.split(".")[0] != "wmdagger_jax":
    return []
  return [f"{base}.{a.name}" if _is_module(root, f"{base}.{a.name}") else base for a in node.names]


def collect_imports(root: pathlib.Path = ROOT):
  """[(module, target, line, at module level, the line's text and the comment line above it)] of
  every package import in root/wmdagger_jax."""
  out = []
  for path in sorted((root / "wmdagger_jax").rglob("*.py")):
    module = _module_name(path, root)
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source)
    top = set()
    for stmt in tree.body:  # module level, also inside a top-level if / try
      for node in ast.walk(stmt) if isinstance(stmt, (ast.If, ast.Try)) else (stmt,):
        top.add(id(node))
    for node in ast.walk(tree):
      for target in _targets(node, module, path.name == "__init__.py", root):
        above = lines[node.lineno - 2] if node.lineno > 1 and lines[node.lineno - 2].strip().startswith("#") else ""
        out.append((module, target, node.lineno, id(node) in top, above + "\n" + lines[node.lineno - 1]))
  return out


def upward_imports(imports) -> list[str]:
  """A stage imported from outside stages/, or a module-level import to a higher floor."""
  bad = []
  for module, target, line, top, _ in imports:
    if target.startswith("wmdagger_jax.stages") and not module.startswith("wmdagger_jax.stages"):
      bad.append(f"{module}:{line} imports the stage {target}")
    elif top and floor_of(target) > floor_of(module):
      bad.append(f"{module}:{line} ({FLOORS[floor_of(module)][0]}) imports {target} ({FLOORS[floor_of(target)][0]})")
  return bad


def import_cycles(imports) -> list[str]:
  """The circles of the module-level import graph (each as a -> b -> a)."""
  graph: dict[str, set[str]] = {}
  for module, target, _, top, _ in imports:
    if top and target != module:
      graph.setdefault(module, set()).add(target)
  state, cycles = {}, []

  def visit(node, stack):
    state[node] = "open"
    for nxt in sorted(graph.get(node, ())):
      if state.get(nxt) == "open":
        cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]))
      elif nxt not in state:
        visit(nxt, stack + [nxt])
    state[node] = "done"

  for node in sorted(graph):
    if node not in state:
      visit(node, [node])
  return cycles


def unexplained_lazy_imports(imports) -> list[str]:
  return sorted({f"{module}:{line}: {text.strip()}" for module, _, line, top, text in imports
                 if not top and "#" not in text})


def test_no_import_runs_up_the_floors_or_into_the_stages():
  bad = upward_imports(collect_imports())
  assert not bad, "\n".join(bad)


def test_module_level_imports_form_no_circle():
  cycles = import_cycles(collect_imports())
  assert not cycles, "\n".join(cycles)


def test_imports_inside_functions_say_why():
  bad = unexplained_lazy_imports(collect_imports())
  assert not bad, "package imports inside a function need a comment saying why:\n" + "\n".join(bad)


def test_the_floors_cover_the_package():
  for path in PKG.rglob("*.py"):
    floor_of(_module_name(path))


def test_the_checks_catch_each_kind_of_violation(tmp_path):
  """The three checks above, run on a small package written here with one violation of each kind
  (absolute and relative spellings), report each one and nothing on its clean modules."""
  files = {
      "__init__.py": "",
      "geometry.py": "import numpy as np\n",
      "stats.py": "from wmdagger_jax import geometry\n",  # clean: same floor
      "flow.py": "from wmdagger_jax.training import trainer\n",  # up: foundation -> library
      "training/__init__.py": "",
      "training/trainer.py": "from ..stages import policy\n",  # a stage from below (relative)
      "training/loop.py": "def f():\n  from wmdagger_jax.models import dit\n  return dit\n",  # lazy, no reason
      "training/ok.py": "def f():\n  from wmdagger_jax.models import dit  # lazy: a reason\n  return dit\n",
      "models/__init__.py": "",
      "models/dit.py": "from . import layers\n",  # circle: dit -> layers -> dit
      "models/layers.py": "from wmdagger_jax.models import dit\n",
      "stages/__init__.py": "",
      "stages/policy.py": "from wmdagger_jax.training import ok\n",  # clean: down
  }
  for name, text in files.items():
    f = tmp_path / "wmdagger_jax" / name
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(text)
  imports = collect_imports(tmp_path)
  up = upward_imports(imports)
  assert sorted(m.split(":")[0] for m in up) == ["wmdagger_jax.flow", "wmdagger_jax.training.trainer"], up
  assert any("imports the stage wmdagger_jax.stages.policy" in m for m in up), up
  assert import_cycles(imports) == ["wmdagger_jax.models.dit -> wmdagger_jax.models.layers -> wmdagger_jax.models.dit"]
  lazy = unexplained_lazy_imports(imports)
  assert len(lazy) == 1 and lazy[0].startswith("wmdagger_jax.training.loop:2"), lazy


def test_the_command_line_and_the_config_import_no_jax():
  """What the reasons above buy: the config, the method registry and the command line's parser stay
  importable without JAX (a wrong command line fails in about a second; tests/test_cli.py runs it)."""
  import subprocess
  import sys
  code = ("import sys; import wmdagger_jax.cli, wmdagger_jax.config, wmdagger_jax.methods, wmdagger_jax.train; "
          "from wmdagger_jax import configs; configs.load('pick_place:tiny'); print('jax' in sys.modules)")
  r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0 and r.stdout.strip() == "False", r.stdout + r.stderr
