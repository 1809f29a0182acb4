"""The package's import structure, read from its source (AST, nothing imported): the library below, the
stages on top, the entry points above them.

- Every module is on a floor (FLOORS); a module-level import of the package goes to the same floor or
  a lower one, never up; nothing outside `stages/` imports a stage (the pipeline finds them by name).
- The module-level imports of the package form no circle.
- An import of the package inside a function says why (a comment on its line or the line above): the entry point's
  deferral of JAX, the method registry's builders (the registry is read by the JAX-free config and
  command line).
"""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "wmdagger_jax"

# Lowest first. The first matching prefix of a module's dotted name (after "wmdagger_jax.") names its floor.
FLOORS = (
    ("foundation", ("geometry", "flow", "stats", "workdir", "video", "parallel", "metrics", "plots")),
    ("domain", ("data", "models", "sim", "methods", "config", "configs", "pipeline")),
    ("library", ("training", "aggregation")),
    ("run directory", ("rundir", "baselines", "report")),
    ("stages", ("stages",)),
    ("entry points", ("sweep", "cli", "train", "bench")),
)


def _module_name(path: pathlib.Path) -> str:
  rel = path.relative_to(ROOT).with_suffix("")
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


def _targets(node: ast.AST, module: str) -> list[str]:
  """The package modules an import statement names (`from wmdagger_jax.x import y` names x.y when y
  is a module of the package, else x)."""
  if isinstance(node, ast.Import):
    return [a.name for a in node.names if a.name.startswith("wmdagger_jax")]
  if not isinstance(node, ast.ImportFrom) or node.level or not (node.module or "").startswith("wmdagger_jax"):
    return []
  out = []
  for a in node.names:
    sub = f"{node.module}.{a.name}"
    is_module = (ROOT / pathlib.Path(*sub.split("."))).with_suffix(".py").exists() or \
        (ROOT / pathlib.Path(*sub.split(".")) / "__init__.py").exists()
    out.append(sub if is_module else node.module)
  return out


def _imports():
  """[(module, target, line, at module level, the line's text and the comment line above it)] of
  every package import."""
  out = []
  for path in sorted(PKG.rglob("*.py")):
    module = _module_name(path)
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source)
    top = set()
    for stmt in tree.body:  # module level, also inside a top-level if / try
      for node in ast.walk(stmt) if isinstance(stmt, (ast.If, ast.Try)) else (stmt,):
        top.add(id(node))
    for node in ast.walk(tree):
      for target in _targets(node, module):
        above = lines[node.lineno - 2] if node.lineno > 1 and lines[node.lineno - 2].strip().startswith("#") else ""
        out.append((module, target, node.lineno, id(node) in top, above + "\n" + lines[node.lineno - 1]))
  return out


def test_no_import_runs_up_the_floors_or_into_the_stages():
  bad = []
  for module, target, line, top, _ in _imports():
    if target.startswith("wmdagger_jax.stages") and not module.startswith("wmdagger_jax.stages"):
      bad.append(f"{module}:{line} imports the stage {target}")
    elif top and floor_of(target) > floor_of(module):
      bad.append(f"{module}:{line} ({FLOORS[floor_of(module)][0]}) imports {target} ({FLOORS[floor_of(target)][0]})")
  assert not bad, "\n".join(bad)


def test_module_level_imports_form_no_circle():
  graph: dict[str, set[str]] = {}
  for module, target, _, top, _ in _imports():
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
  assert not cycles, "\n".join(cycles)


def test_imports_inside_functions_say_why():
  bad = sorted({f"{module}:{line}: {text.strip()}" for module, _, line, top, text in _imports()
                if not top and "#" not in text})
  assert not bad, "package imports inside a function need a comment saying why:\n" + "\n".join(bad)


def test_the_floors_cover_the_package():
  for path in PKG.rglob("*.py"):
    floor_of(_module_name(path))


def test_the_command_line_and_the_config_import_no_jax():
  """What the reasons above buy: the config, the method registry and the command line's parser stay
  importable without JAX (a wrong command line fails in about a second; tests/test_cli.py runs it)."""
  import subprocess
  import sys
  code = ("import sys; import wmdagger_jax.cli, wmdagger_jax.config, wmdagger_jax.methods, wmdagger_jax.train; "
          "from wmdagger_jax import configs; configs.load('pick_place:tiny'); print('jax' in sys.modules)")
  r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0 and r.stdout.strip() == "False", r.stdout + r.stderr
