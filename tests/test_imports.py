"""The house's import rules, checked on the source: nothing under p2data/ or p2net/
imports cli/, and the import graph of p2data, p2net and cli has no circle (imports anywhere
in a file count, module level or inside functions)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]
PACKAGES = ("p2data", "p2net")
#: The graph checked for circles also holds the CLI (p2net.train -> cli.p2net -> p2net.train
#: was one).
GRAPH = (*PACKAGES, "cli")
#: Folders installed under another name (pyproject.toml's package-dir).
INSTALLED = {"cli": "p2data_cli"}


def _modules(packages: tuple[str, ...] | None = None) -> dict[str, Path]:
    out = {}
    for pkg in packages or PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[INSTALLED.get(pkg, pkg) + name[len(pkg):]] = p
    return out


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """Modules of ``known`` (or p2data_cli.*) that the file imports."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    here = name if is_pkg else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = here.split(".")[: len(here.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            # "from pkg import mod" imports the module when it is one
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                       for a in node.names]
        else:
            continue
        for t in targets:
            if t == "p2data_cli" or t.startswith("p2data_cli."):
                out.add(t)
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t:
                out.add(t)
    out.discard(name)
    return out


def test_no_library_module_imports_the_cli():
    mods = _modules()
    bad = {n: sorted(i for i in _imports(p, n, set(mods)) if i.split(".")[0] == "p2data_cli")
           for n, p in mods.items()}
    assert not {n: v for n, v in bad.items() if v}


def test_the_import_graph_has_no_circle():
    mods = _modules(GRAPH)
    graph = {n: {i for i in _imports(p, n, set(mods)) if i in mods} for n, p in mods.items()}
    # A package imports its parent's __init__ implicitly; that is not a circle to report.
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "import circles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_checker_sees_a_circle_and_a_cli_import(tmp_path, monkeypatch):
    # The rules above must be able to fail: a hand-made package with both faults.
    pkg = tmp_path / "p2net"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from p2net import b\nimport p2data_cli.main\n")
    (pkg / "b.py").write_text("def f():\n    from p2net.a import x\n")
    me = sys.modules[__name__]
    monkeypatch.setattr(me, "ROOT", tmp_path)
    monkeypatch.setattr(me, "PACKAGES", ("p2net",))
    monkeypatch.setattr(me, "GRAPH", ("p2net",))
    mods = _modules()
    assert _imports(mods["p2net.a"], "p2net.a", set(mods)) == {"p2net.b", "p2data_cli.main"}
    try:
        test_the_import_graph_has_no_circle()
    except AssertionError as e:
        assert "p2net.a -> p2net.b -> p2net.a" in str(e)
    else:
        raise AssertionError("the circle was not found")


def test_every_package_folder_is_installed():
    """pyproject.toml lists its packages by hand (two are installed under other names):
    every folder with an __init__.py must be among them."""
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    dirs = {v: k for k, v in cfg["package-dir"].items()}
    found = set()
    for top in (*PACKAGES, *dirs):
        for init in (ROOT / top).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT).parts
            found.add(".".join((dirs.get(parts[0], parts[0]), *parts[1:])))
    assert found == listed, (sorted(found - listed), sorted(listed - found))
