"""Everything the documentation and code comments cite exists in the repository: file paths, relative
Markdown links and their #anchors; nothing cites files kept outside it (a DESIGN.md other than the
project's docs/DESIGN.md, STYLE.md, notes/)."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
SKIP = (".git", ".venv", "build", "dist", "runs", "workdirs", ".pytest_cache", "__pycache__")
PATH = re.compile(r"(?<![\w/.<-])((?:docs|launch|tests|notebooks|configs|wmdagger_jax|bench)/[\w./-]*\.(?:md|py|sh|sbatch|ipynb|toml))")
LINK = re.compile(r"\]\(([^)\s]+)\)")
OUTSIDE = re.compile(r"\bSTYLE\.md|(?<![\w/])notes/\w+\.md|\.\./shared")
# the project's own design document is docs/DESIGN.md: cited by that path, or by its bare name from a
# sibling file in docs/; a bare DESIGN.md anywhere else means the one kept outside the repository
OUTSIDE_DESIGN = re.compile(r"(?<!docs/)\bDESIGN\.md")


def _files(scope=("wmdagger_jax", "docs", "launch", "notebooks", "configs", "bench")):
  """The README and top-level docs, and the package, docs, launchers, notebooks, configs and bench
  scripts (not bench/results: reports archived as they were written, nor the tests' own data)."""
  for p in ROOT.rglob("*"):
    rel = p.relative_to(ROOT)
    if not p.is_file() or p.suffix not in (".py", ".md", ".sh", ".sbatch", ".ipynb", ".toml", ".txt"):
      continue
    if any(part in SKIP or part.endswith(".egg-info") for part in rel.parts) or rel.parts[:2] == ("bench", "results"):
      continue
    if len(rel.parts) == 1 or rel.parts[0] in scope:
      yield p


def _anchors(md: pathlib.Path) -> set[str]:
  heads = re.findall(r"^#+\s+(.+)$", md.read_text(), flags=re.M)
  return {re.sub(r"[^\w\- ]", "", h).strip().lower().replace(" ", "-") for h in heads}


def test_cited_paths_exist():
  missing = []
  for f in _files():
    text = f.read_text(errors="replace")
    for m in PATH.finditer(text):
      path = m.group(1).rstrip(".")
      target = path.split("#")[0]
      if not (ROOT / target).exists():
        missing.append(f"{f.relative_to(ROOT)}: {path}")
    if f.suffix == ".md":
      for m in LINK.finditer(text):
        link = m.group(1)
        if "://" in link or link.startswith(("#", "mailto:")):
          continue
        target, _, anchor = link.partition("#")
        dest = (f.parent / target).resolve()
        if not dest.exists():
          missing.append(f"{f.relative_to(ROOT)}: link {link}")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
          missing.append(f"{f.relative_to(ROOT)}: anchor {link}")
  assert not missing, "\n".join(missing)


def test_nothing_cites_files_outside_the_repository():
  hits = []
  for f in _files(scope=("wmdagger_jax", "docs", "launch", "notebooks", "configs", "bench", "tests")):
    if f.name == "test_docs.py":
      continue
    text = f.read_text(errors="replace")
    patterns = (OUTSIDE,) if f.relative_to(ROOT).parts[0] == "docs" else (OUTSIDE, OUTSIDE_DESIGN)
    hits += [f"{f.relative_to(ROOT)}: {m.group(0)}" for pat in patterns for m in pat.finditer(text)]
  assert not hits, "\n".join(hits)
