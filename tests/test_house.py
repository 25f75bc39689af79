"""The house rules, read from the code's own imports: one-way rooms, no import circle, one
MCAP reader, nothing generic installed at the top level."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - 3.10 only
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
#: Installed package -> source folder (pyproject's package-dir).
FOLDERS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
#: Rooms from the bottom up; a room may import only rooms below it (and itself).
ORDER = ["uvta", "uvta.drivers", "uvta.ik", "uvta.capture", "uvta.calibration", "uvta.training",
         "uvta.sim"]  # fmt: skip


def _modules() -> dict[str, Path]:
    out = {}
    for pkg, folder in FOLDERS.items():
        for path in sorted((ROOT / folder).glob("*.py")):
            name = pkg if path.stem == "__init__" else f"{pkg}.{path.stem}"
            out[name] = path
    for path in sorted((ROOT / "uvta" / "archive").glob("*.py")):
        out["uvta.archive" + ("" if path.stem == "__init__" else f".{path.stem}")] = path
    return out


def _imports(path: Path) -> set[str]:
    """Every module an import statement anywhere in the file names (lazy ones included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
    return found


def _named(path: Path, modules: set[str]) -> set[str]:
    """Modules a string in the file names whole ("uvta.sim.rig", "uvta.sim.rig:open"): an
    import by name (importlib, a table of module names) that no import statement shows.
    Package names alone do not count: metadata records share them ("uvta.calibration")."""
    strings = (
        node.value.split(":")[0]
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Constant) and isinstance(node.value, str)
    )
    return {s for s in strings if s in modules and s.count(".") >= 2}


def _room(module: str) -> str:
    parts = module.split(".")
    if len(parts) >= 2 and ".".join(parts[:2]) in ORDER:
        return ".".join(parts[:2])
    return "uvta"


def _graph(by_name: bool = False) -> dict[str, set[str]]:
    """Module -> the modules it imports (and, `by_name`, the ones it names in a string)."""
    mods = _modules()
    out = {m: {i for i in _imports(p) if i in mods and i != m} for m, p in mods.items()}
    if by_name:
        for m, p in mods.items():
            out[m] |= _named(p, set(mods)) - {m}
    return out


def test_rooms_import_one_way():
    bad = []
    for mod, deps in _graph(by_name=True).items():
        for dep in deps:
            if ORDER.index(_room(dep)) > ORDER.index(_room(mod)):
                bad.append(f"{mod} -> {dep}")
    assert not bad, "imports against the room order: " + ", ".join(sorted(bad))


def test_drivers_know_only_the_vocabulary():
    # the vocabulary, and the TOML loader every config file shares
    allowed = ("uvta.drivers", "uvta.hand", "uvta.tomlsection")
    bad = [f"{m} -> {d}" for m, deps in _graph().items() if m.startswith("uvta.drivers")
           for d in deps if not d.startswith(allowed)]  # fmt: skip
    assert not bad, bad


def test_a_module_named_in_a_string_counts_as_imported(tmp_path):
    """The house test sees an upward import by name, e.g. a table handing importlib
    "uvta.sim.rig", as it sees an import statement."""
    path = tmp_path / "m.py"
    path.write_text(
        'TABLE = {"sim": ("uvta.sim.rig", "open"), "ep": "uvta.sim.evaluate:main"}\n'
        '"""Prose may say uvta.sim.rig."""\nRECORD = "uvta.sim"\n'
    )
    modules = {"uvta.sim", "uvta.sim.rig", "uvta.sim.evaluate", "uvta.capture.cli"}
    assert _named(path, modules) == {"uvta.sim.rig", "uvta.sim.evaluate"}


def test_capture_never_names_the_simulator():
    """The simulated rig reaches capture as a third party's rig would (an entry point), so
    capture neither imports nor names it, in code or in its docstrings."""
    bad = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "capture").glob("*.py"))
           if "uvta.sim" in p.read_text()]  # fmt: skip
    assert not bad, bad


def test_no_import_circle():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(m: str, trail: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                raise AssertionError("import circle: " + " -> ".join([*trail, m, d]))
            if d not in state:
                visit(d, [*trail, m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def test_one_module_reads_mcap():
    # Tests may read files with the mcap library itself: an independent reader of our files.
    readers = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*.py")
               if not {".venv", "tests"} & set(p.relative_to(ROOT).parts)
               and "mcap.reader" in _imports(p)]  # fmt: skip
    assert readers == ["uvta/archive/reader.py"], readers


def test_nothing_generic_installed_at_the_top_level():
    assert set(FOLDERS) <= {p for p in FOLDERS if p == "uvta" or p.startswith("uvta.")}
    assert not (ROOT / "tools" / "__init__.py").exists()  # benchmarks are scripts, not a package


def test_the_project_cites_only_its_own_documents():
    """A user's clone has no design notes or shared folder beside it: the code, the docs and
    the benchmarks point at docs/ and README instead."""
    roots = [*FOLDERS.values(), "docs", "tools"]
    files = [p for r in roots for p in (ROOT / r).rglob("*")
             if p.suffix in (".py", ".md", ".toml", ".json") and p.is_file()]  # fmt: skip
    files.append(ROOT / "README.md")
    bad = [
        str(p.relative_to(ROOT))
        for p in files
        if any(w in p.read_text(errors="replace") for w in ("DESIGN.md", "shared/reference"))
    ]
    assert not bad, bad
