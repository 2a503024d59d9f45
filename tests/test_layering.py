"""The layers import one way: drivers <- sim_backends <- hil, and calibration below hil.

The import graph is read from the source files with `ast` (nothing is imported, so a rule is
checked even where importing would fail): every `import` and `from ... import`, at module level
or inside a function, except those under `if TYPE_CHECKING:`. `from pkg import name` depends
on `pkg.name` where that is a module of the project, else on `pkg`.

In hil/tracking only the modules that train or evaluate detectors on simulated data
(`TRACKING_OFFLINE`) may import the simulator; the modules a run uses may not.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("drivers", "sim_backends", "calibration", "hil")

# hil/tracking modules that train or evaluate detectors on simulated data: they may use the simulator
TRACKING_OFFLINE = frozenset({
    "hil.tracking.learned.dataset", "hil.tracking.learned.train", "hil.tracking.learned.evaluate",
    "hil.tracking.learned.commands", "hil.tracking.learned.head_fit", "hil.tracking.learned.recorded_head",
    "hil.tracking.learned.rig_world", "hil.tracking.learned.rig_dataset",
})


@dataclass(frozen=True)
class Import:
    importer: str          # dotted module name
    imported: str          # dotted module name (of the project or not)
    path: Path
    line: int

    def __str__(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line} imports {self.imported}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def project_modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _type_checking_only(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else ""
            if name == "TYPE_CHECKING":
                return True
    return False


def _resolve(importer: str, is_package: bool, module: str | None, level: int) -> str:
    if level == 0:
        return module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, module] if module else base)


@cache
def imports() -> tuple[Import, ...]:
    modules = project_modules()
    out: list[Import] = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        is_package = path.name == "__init__.py"
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, is_package, node.module, node.level)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            if _type_checking_only(node, parents):
                continue
            out += [Import(name, t, path, node.lineno) for t in dict.fromkeys(targets)]
    return tuple(out)


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def violations(importer_package: str, forbidden: tuple[str, ...], allowed: frozenset[str] = frozenset()) -> list[str]:
    return [str(i) for i in imports() if _in(i.importer, importer_package) and i.importer not in allowed
            and any(_in(i.imported, f) for f in forbidden)]


def test_the_graph_sees_the_imports_it_should():
    """The reader itself: known edges are found, relative imports resolved, the stdlib left out."""
    edges = {(i.importer, i.imported) for i in imports()}
    assert ("hil.tracking.tracker", "hil.tracking.selection") in edges
    assert ("hil.scoring", "hil.recording.reader") in edges
    assert ("hil.recording.reader", "drivers.geometry") in edges
    assert len(project_modules()) > 50
    assert _resolve("hil.tracking.learned.model", False, "waveforms", 1) == "hil.tracking.learned.waveforms"
    assert _resolve("hil.tracking", True, None, 2) == "hil"


def test_drivers_import_nothing_of_the_layers_above():
    assert violations("drivers", ("sim_backends", "calibration", "hil")) == []


def test_sim_backends_import_nothing_of_hil():
    assert violations("sim_backends", ("hil", "calibration")) == []


def test_calibration_imports_nothing_of_hil_or_the_simulator():
    assert violations("calibration", ("hil", "sim_backends")) == []


def test_tracking_inference_imports_nothing_of_the_simulator():
    assert violations("hil.tracking", ("sim_backends",), allowed=TRACKING_OFFLINE) == []


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for root in sorted(edges):
        if root in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    component.append(m)
                    if m == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def _project_graph() -> dict[str, set[str]]:
    modules = project_modules()
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for i in imports():
        if i.imported in modules and i.imported != i.importer:
            edges[i.importer].add(i.imported)
    return edges


def test_cycle_finder_finds_a_cycle_and_only_that():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    assert _cycles(_project_graph()) == []

