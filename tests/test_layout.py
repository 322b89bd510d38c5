"""The source layout, read with ast (no imports, no bpy): the core's modules import each other without a cycle, and
roifmap_addon/api.py, the scripts' one import, is a facade that re-exports every name the add-on and its callers use.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
ADDON = REPO_ROOT / "roifmap_addon"


def _relative_imports(path: Path, modules: set[str]) -> set[str]:
    """The sibling modules `path` imports relatively, anywhere in the file (a late import inside a function closes
    a cycle just the same); ``from . import name`` of a name that is no module imports the package's __init__."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if not isinstance(node, ast.ImportFrom) or node.level == 0:
            continue
        assert node.level == 1, f"{path.name}:{node.lineno} imports from outside its package"
        if node.module:
            found.add(node.module.split(".")[0])
        else:
            found.update(alias.name if alias.name in modules else "__init__" for alias in node.names)
    return found


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of `graph` (module -> modules it imports) as a path [a, b, ..., a], or None."""
    state: dict[str, str] = {}  # "open" while on the current path, "done" once every import below it is seen

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt, [*path, nxt])):
                return found
        state[node] = "done"
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start, [start])):
            return found
    return None


def test_the_cycle_finder_finds_cycles():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"x": {"y"}, "y": {"y"}}) == ["y", "y"]


def test_core_modules_import_each_other_without_a_cycle():
    paths = sorted((REPO_ROOT / "core").glob("*.py"))
    modules = {p.stem for p in paths}
    graph = {p.stem: _relative_imports(p, modules) & modules for p in paths}
    assert graph["partial"] and graph["pairwise"], "the core's modules should import each other relatively"
    assert (cycle := _cycle(graph)) is None, "core import cycle: " + " -> ".join(cycle)


def _api_uses(source: str) -> set[str]:
    """Names read as ``api.<name>`` in Python `source`."""
    return {
        node.attr
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "api"
    }


def _module_names(tree: ast.Module) -> tuple[set[str], set[str], list[str]]:
    """(names api.py imports from its package, names it defines, its __all__)."""
    imported, defined, exported = set(), set(), []
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            imported.update(alias.asname or alias.name for alias in node.names)
        elif isinstance(node, ast.FunctionDef | ast.ClassDef):
            defined.add(node.name)
        elif isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            exported = ast.literal_eval(node.value)
    return imported, defined, exported


def test_api_re_exports_every_name_the_add_on_and_its_callers_use():
    tree = ast.parse((ADDON / "api.py").read_text(encoding="utf-8"))
    imported, defined, exported = _module_names(tree)
    assert len(exported) == len(set(exported))
    assert set(exported) == {n for n in imported | defined if not n.startswith("_")}, "__all__ lists what api binds"
    callers = [
        *sorted(p for p in ADDON.glob("*.py") if p.name != "api.py"),
        *sorted((REPO_ROOT / "tests" / "addon").glob("*.py")),
        REPO_ROOT / "scripts" / "demo.py",
    ]
    used = {(str(p.relative_to(REPO_ROOT)), name) for p in callers for name in _api_uses(p.read_text(encoding="utf-8"))}
    missing = sorted(f"{where}: api.{name}" for where, name in used if name not in exported)
    assert used and not missing, f"used through api but not re-exported by it: {missing}"
    # the README's headless example
    readme = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    example = readme.split("from bl_ext.user_default.roifmap.roifmap_addon import api", 1)[1].split("```", 1)[0]
    assert {"set_roi_from_vertex_group", "refine_and_transfer", "contact_sheet"} <= _api_uses(example) <= set(exported)


def test_api_is_a_facade_and_every_add_on_module_says_what_it_is_for():
    tree = ast.parse((ADDON / "api.py").read_text(encoding="utf-8"))
    _, defined, _ = _module_names(tree)
    # the three steps' chain is all api.py defines; the steps and the rest live in modules named for them
    assert defined == {"refine_and_transfer"}, f"api.py should only gather names, it defines {sorted(defined)}"
    for path in sorted(ADDON.glob("*.py")):
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")))
        assert doc and len(doc) > 40, f"{path.name} starts with no docstring saying what it holds"
