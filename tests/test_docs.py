"""The documentation stays true to the repository: the README is short and keeps its two
commands; every link, image and anchor in README.md and docs/ resolves; the paths and
module names they give exist; every "docs/method.md ..." citation and every "eq. (n)" in
the code names a section or an equation of docs/method.md; its equation table names real
functions; nothing points outside the repository; the docs carry no dated history."""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
METHOD = ROOT / "docs" / "method.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
CODE_DIRS = ("src", "tools", "benchmarks", "tests")
INSTALL = "python3 -m venv .venv && .venv/bin/pip install '.[dev]' && .venv/bin/handstudio"
N_EQUATIONS = 26


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


def _code_files(dirs=CODE_DIRS) -> list:
    return sorted(p for d in dirs for p in (ROOT / d).rglob("*.py") if "__pycache__" not in p.parts)


def _text(p: Path) -> str:
    return p.read_text(encoding="utf-8")


def _without_code_blocks(md: str) -> str:
    """Markdown with fenced code blocks blanked (their text is not rendered as links)."""
    return re.sub(r"^```.*?^```", "", md, flags=re.DOTALL | re.MULTILINE)


# ---- markdown headings and GitHub anchors ------------------------------------------------

def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    s = re.sub(r"[`*_]", "", heading.strip().lower())
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def _headings(md: str) -> list:
    return [m.group(2).strip() for m in re.finditer(r"^(#{1,6})\s+(.+?)\s*#*\s*$",
                                                    _without_code_blocks(md), re.M)]


def _anchors(md: str) -> set:
    seen, out = {}, set()
    for h in _headings(md):
        s = _slug(h)
        n = seen.get(s, 0)
        out.add(s if n == 0 else f"{s}-{n}")
        seen[s] = n + 1
    return out


# ---- README -------------------------------------------------------------------------------

def test_readme_is_short_and_keeps_its_two_commands():
    text = _text(README)
    assert len(text) < 15_000, f"README.md is {len(text)} characters (limit 15,000)"
    assert INSTALL in text, "README lost the install-and-launch command"
    ci = _text(ROOT / ".ci" / "run")
    test_cmd = re.search(r"^TEST_COMMAND='(.*)'$", ci, re.M).group(1)
    assert test_cmd in text, "README lost the test command that .ci/run runs"


# ---- links, images, anchors ---------------------------------------------------------------

def _links(md: str) -> list:
    """(target, is_image) of every inline markdown link and image outside code blocks."""
    body = _without_code_blocks(md)
    body = re.sub(r"`[^`\n]*`", "", body)                   # inline code is not a link
    return [(m.group(2).strip().split()[0], m.group(1) == "!")
            for m in re.finditer(r"(!?)\[[^\]]*\]\(([^)\s]+(?:\s+\"[^\"]*\")?)\)", body)]


@pytest.mark.parametrize("doc", DOCS, ids=_rel)
def test_links_and_images_resolve(doc):
    problems = []
    links = _links(_text(doc))
    for target, is_image in links:
        if re.match(r"[a-z]+://|mailto:", target):
            continue                                        # external: not checked offline
        path, _, frag = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            problems.append(f"{target}: no such file")
            continue
        if is_image and dest.suffix.lower() not in (".png", ".jpg", ".jpeg", ".gif", ".svg"):
            problems.append(f"{target}: not an image")
        if frag:
            if dest.suffix != ".md":
                problems.append(f"{target}: anchor into a non-markdown file")
            elif frag not in _anchors(_text(dest)):
                problems.append(f"{target}: no heading with anchor #{frag} in {_rel(dest)}")
    assert not problems, f"{_rel(doc)}:\n  " + "\n  ".join(problems)


def test_every_doc_is_reachable_from_the_readme():
    """A page nobody links to is a page nobody reads."""
    reached, todo = {README.resolve()}, [README]
    while todo:
        doc = todo.pop()
        for target, _ in _links(_text(doc)):
            path = target.partition("#")[0]
            if not path or re.match(r"[a-z]+://", target):
                continue
            dest = (doc.parent / path).resolve()
            if dest.suffix == ".md" and dest.exists() and dest not in reached:
                reached.add(dest)
                todo.append(dest)
    missing = [_rel(d) for d in DOCS if d.resolve() not in reached]
    assert not missing, f"not linked from README.md (directly or through docs/): {missing}"


# ---- paths and module names named in the docs ---------------------------------------------

PATH_RE = re.compile(r"(?<![\w./-])((?:src|engine|app|tests|benchmarks|tools|resources|examples|docs)"
                     r"/[A-Za-z0-9_./-]*[A-Za-z0-9_])")


def _path_exists(p: str) -> bool:
    return (ROOT / p).exists() or (ROOT / (p + ".py")).exists()


@pytest.mark.parametrize("doc", DOCS, ids=_rel)
def test_repository_paths_in_docs_exist(doc):
    bad = sorted({m.group(1) for m in PATH_RE.finditer(_text(doc)) if not _path_exists(m.group(1))})
    assert not bad, f"{_rel(doc)} names paths that do not exist: {bad}"


def test_repository_paths_in_code_comments_exist():
    """Docstrings and comments name modules by their path (src/handstudio/engine/fit/energy.py): those
    paths must survive moves. (tests/ is left out: it quotes other projects' paths.)"""
    bad = []
    for f in _code_files(("src", "tools", "benchmarks")):
        for m in PATH_RE.finditer(_text(f)):
            if not _path_exists(m.group(1)):
                bad.append(f"{_rel(f)}: {m.group(1)}")
    assert not bad, "paths that do not exist:\n  " + "\n  ".join(sorted(set(bad)))


@cache
def _module_names(path: Path) -> frozenset:
    """Top-level names of a module, and Class.method for its classes (AST, no import)."""
    tree = ast.parse(_text(path))
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
            if isinstance(node, ast.ClassDef):
                for sub in node.body:
                    if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        names.add(f"{node.name}.{sub.name}")
                    elif isinstance(sub, ast.AnnAssign) and isinstance(sub.target, ast.Name):
                        names.add(f"{node.name}.{sub.target.id}")
        elif isinstance(node, ast.Assign):
            names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return frozenset(names)


def _module_file(parts: list):
    p = ROOT.joinpath(*parts)
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    return None


def _resolve_dotted(dotted: str) -> bool:
    """handstudio.engine.fit.energy.frame_terms -> src/handstudio/engine/fit/energy.py has
    frame_terms."""
    parts = dotted.split(".")
    if parts[0] == "handstudio":
        parts = ["src", *parts]
    for i in range(len(parts), 0, -1):
        f = _module_file(parts[:i])
        if f is not None:
            rest = parts[i:]
            return not rest or ".".join(rest[:2]) in _module_names(f) or rest[0] in _module_names(f)
    return False


@pytest.mark.parametrize("doc", DOCS, ids=_rel)
def test_dotted_module_names_in_docs_resolve(doc):
    found = re.findall(r"\bhandstudio\.(?:engine|app)(?:\.[A-Za-z_]\w*)+", _text(doc))
    bad = sorted({d for d in found if not _resolve_dotted(d)})
    assert not bad, f"{_rel(doc)} names modules or functions that do not exist: {bad}"
    # the bare form (engine.fit.x) is not importable since the package is `handstudio`
    bare = sorted(set(re.findall(r"(?<![\w./])engine\.(?:core|model|surface|data|formats|solve|"
                                 r"fit|learn|evaluate|files|jobs)\.\w+", _text(doc))))
    assert not bare, f"{_rel(doc)}: write handstudio.{bare[0]} (not importable as written): {bare}"


def test_python_snippets_in_docs_import():
    """The import lines of the docs' ```python blocks run against the installed package."""
    imports = []
    for doc in DOCS:
        for block in re.findall(r"^```python\n(.*?)^```", _text(doc), re.DOTALL | re.MULTILINE):
            imports += [m.group(0) for m in re.finditer(
                r"^(?:from handstudio[\w.]* import \([^)]*\)|from handstudio[\w.]* import [^\n]+"
                r"|import handstudio[\w.]*)", block, re.M)]
    assert imports, "no python snippets found in the docs"
    r = subprocess.run([sys.executable, "-c", "\n".join(imports)], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]


# ---- docs/method.md: sections, equations, citations --------------------------------------

def _method_sections() -> set:
    """Section numbers (2, 3.1.2, ...) and words of the headings of docs/method.md."""
    out = set()
    for h in _headings(_text(METHOD)):
        m = re.match(r"(\d+(?:\.\d+)*)\.?\s+(.*)", h)
        if m:
            out.add(m.group(1))
    return out


def _method_equations() -> set:
    return {int(n) for n in re.findall(r"\\tag\{(\d+)\}", _text(METHOD))}


def _numbers(spec: str) -> list:
    """'(12)-(16)' / '25-26' / '13/15' / '(13)+(15)' / '1-7' -> the equation numbers named."""
    out = []
    for a, b in re.findall(r"(\d+)\)?\s*(?:-\s*\(?(\d+))?", spec):
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def test_method_has_every_equation_and_section():
    eqs = _method_equations()
    assert eqs == set(range(1, N_EQUATIONS + 1)), f"equations tagged in method.md: {sorted(eqs)}"
    secs = _method_sections()
    for s in ("1", "2", "2.1", "2.2", "2.3", "2.4", "3", "3.1", "3.1.1", "3.1.2", "3.1.3",
              "3.1.4", "3.1.5", "4", "4.1", "4.2", "4.3", "4.4", "4.5", "5", "5.1", "5.2",
              "5.3", "6"):
        assert s in secs, f"docs/method.md has no section {s}"


# what may follow "docs/method.md" when the page is mentioned rather than cited
MENTION = r"(?:in the repository|\(|\)|`|all name|is the|writes it|and\b)"
CITATION = re.compile(r"docs/method\.md(?:,|:)?\s+((?:sections?\s+)?[^\n]{0,40})")


def _citations():
    """(file, what follows 'docs/method.md') for every citation in the code and the docs."""
    out = []
    for f in _code_files() + DOCS:
        if f.name == "test_docs.py":
            continue
        for m in CITATION.finditer(_text(f)):
            out.append((_rel(f), m.group(1)))
    return out


def test_every_method_citation_resolves():
    secs, eqs = _method_sections(), _method_equations()
    text = _text(METHOD)
    headings = " ".join(_headings(text))
    bad, checked = [], 0
    for where, cite in _citations():
        c = re.sub(r"^sections?\s+", "", cite)
        if m := re.match(r"eqs?\.\s*(\(?\d+\)?(?:\s*-\s*\(?\d+\)?)?)", c):
            missing = [n for n in _numbers(m.group(1)) if n not in eqs]
        elif m := re.match(r"(\d+(?:\.\d+)*)(?:\s*-\s*(\d+(?:\.\d+)*))?", c):
            missing = [s for s in m.groups() if s and s not in secs]
            q = re.match(r"\d+(?:\.\d+)*\s+\"([^\"]+)\"", c)      # section 5 "Template"
            if q and q.group(1) not in text:
                missing.append(q.group(1))
        elif m := re.match(r"(Algorithm 1|Discussion|Fig\. \d+)", c):
            missing = [] if m.group(1) in headings or m.group(1) in text else [m.group(1)]
        elif not c.strip() or re.match(MENTION, c):
            continue                                  # a mention of the file, not a citation
        else:
            missing = [f"unrecognised citation {c!r}"]
        checked += 1
        if missing:
            bad.append(f"{where}: docs/method.md {cite.strip()!r}: missing {missing}")
    assert checked >= 20, f"only {checked} citations found: the pattern no longer matches"
    assert not bad, "\n".join(bad)


def test_every_equation_cited_in_the_engine_is_in_method():
    eqs = _method_equations()
    spec = re.compile(r"\beqs?\.\s*((?:\(?\d+\)?(?:\s*(?:-|/|\+|,|and)\s*)?)+)", re.I)
    bad, n = [], 0
    for f in _code_files(("src/handstudio/engine",)):
        for m in spec.finditer(_text(f)):
            for eq in _numbers(m.group(1)):
                n += 1
                if eq not in eqs:
                    bad.append(f"{_rel(f)}: eq. {eq}")
    assert n >= 50, f"only {n} equation citations found in engine/: the pattern no longer matches"
    assert not bad, "equations cited in engine/ but not in docs/method.md: " + ", ".join(bad)


def _equation_table() -> list:
    """Rows (label, module cell) of method.md's 'Equation -> module' table."""
    text = _text(METHOD)
    start = text.index("## Equation -> module")
    rows = []
    for line in text[start:].splitlines()[1:]:
        if line.startswith("## "):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0] not in ("eq.", "---"):
            rows.append((cells[0], cells[2]))
    return rows


def test_equation_table_covers_every_equation_and_names_real_functions():
    rows = _equation_table()
    listed = {int(n) for label, _ in rows for n in re.findall(r"^\((\d+)\)$", label)}
    assert listed == set(range(1, N_EQUATIONS + 1)), \
        f"equations missing from the table: {sorted(set(range(1, N_EQUATIONS + 1)) - listed)}"
    bad = []
    for label, cell in rows:
        # "`engine/x.py`: `f`, `C.m`; `engine/y.py`: `g`" -> per module, its names
        for part in cell.split(";"):
            mods = re.findall(r"`(src/handstudio/(?:engine|app)/[\w/]+\.py)`", part)
            if not mods:
                bad.append(f"{label}: no module in {part!r}")
                continue
            f = ROOT / mods[-1]
            if not f.is_file():
                bad.append(f"{label}: {mods[-1]} does not exist")
                continue
            after = part.split(f"`{mods[-1]}`", 1)[1]
            for name in re.findall(r"`([A-Za-z_][\w.]*)`", after):
                if name not in _module_names(f):
                    bad.append(f"{label}: {mods[-1]} has no {name}")
    assert not bad, "\n".join(bad)


# ---- nothing outside the repository, no dated history ------------------------------------

# written with character classes so that `git grep PAPER` / `git grep shared/` do not find
# this file itself
OUTSIDE = re.compile(r"P[A]PER[.]md|\bP[A]PER\s+\d|[.][.]/shared\b|\bshared[/](?:design|seed)\b"
                     r"|paper[-]zh")


def test_nothing_points_outside_the_repository():
    files = subprocess.run(["git", "ls-files"], capture_output=True, text=True, cwd=ROOT,
                           timeout=60).stdout.split()
    if not files:
        pytest.skip("not a git checkout")
    bad = []
    for name in files:
        p = ROOT / name
        if p.suffix.lower() not in (".py", ".md", ".toml", ".txt", ".json", ".cfg", ".yml",
                                    ".yaml", ".sh", "") or not p.is_file():
            continue
        for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                bad.append(f"{name}:{i}: {line.strip()[:90]}")
    assert not bad, "references to files outside the repository:\n  " + "\n  ".join(bad)


HISTORY = re.compile(r"\b(?:[Uu]ntil|[Ss]ince|[Oo]n|[Bb]efore|[Aa]fter)\s+20\d\d-\d\d-\d\d\b"
                     r"|\b20\d\d-\d\d-\d\d\b(?!T\d)|\bsession \d+\b|\bearlier versions?\b"
                     r"|\bbefore this (?:work|change|fix)\b|\bat commit [0-9a-f]{7,}\b")


@pytest.mark.parametrize("doc", DOCS, ids=_rel)
def test_docs_carry_no_dated_history(doc):
    """History belongs to `git log`, not to the pages a user reads."""
    hits = [m.group(0) for m in HISTORY.finditer(_text(doc))]
    assert not hits, f"{_rel(doc)}: {hits}"
