"""Import layers of ovmap: no module imports a higher layer, no modules import each other in a
cycle, and ``eval`` imports nothing of ovmap.

Every ``import`` and ``from … import`` of every module under ``ovmap/`` counts: top-level ones,
those inside functions and those under ``if TYPE_CHECKING:`` (a lazy import still couples the
layers). A module belongs to the layer of the longest name in ``LAYERS`` that is it or a package
above it. Within a layer modules may import each other, as long as no cycle forms.

Run this file as a script to print the layers (``python tests/test_layers.py``).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS: tuple[tuple[str, ...], ...] = (
    ("ovmap", "ovmap.errors"),
    ("ovmap.utils",),
    ("ovmap.ops",),
    ("ovmap.data",),
    ("ovmap.segment2d",),
    ("ovmap.synthetic",),
    ("ovmap.stages",),
    ("ovmap.caches",),
    ("ovmap.map", "ovmap.embed", "ovmap.query"),
    ("ovmap.pipeline", "ovmap.live"),
    ("ovmap.compare", "ovmap.export", "ovmap.viz", "ovmap.live.rerun_log", "ovmap.semantic"),
    ("ovmap.config",),
    (
        "ovmap.run_folder",
        "ovmap.job",
        "ovmap.run",
        "ovmap.query_cli",
        "ovmap.superpoints_cli",
        "ovmap.live.cli",
        "ovmap.view",
        "ovmap.view_cli",
    ),
    ("ovmap.testing",),
)
"""ovmap's import layers, bottom first: a module may import its own layer and those below.

``ovmap`` (the package root) only re-exports the error types. The map, the stage that gives its
instances CLIP features and the text queries share a layer: the embed stage fills a map, and
``InstanceMap.query`` loads the map's CLIP model (``ovmap.embed.clip``) through ``ovmap.query``.
The viewers (``ovmap.viz``'s pictures with ``ovmap.compare``'s error colours,
``ovmap.live.rerun_log``'s rerun logger) sit above the map and the live mapper they draw; the web viewer
(``ovmap.view``) loads a run's scenes through the job, so it sits with the commands. ``ovmap.testing`` (fake devices, scene writers for tests) may import
anything and nothing imports it. ``eval`` (the evaluator) imports no ovmap module; ovmap may
import it.
"""

__all__ = ["LAYERS", "Import", "layer_lines", "layer_of", "module_imports"]


class Import(NamedTuple):
    """One import statement's edge: ``source`` (file ``path``, line ``line``) imports ``target``."""

    source: str
    target: str
    path: Path
    line: int

    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line} imports {self.target}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_modules(package: str) -> dict[str, Path]:
    """Every module of ``package`` (a folder under the repository root): dotted name → file."""
    return {_module_name(p): p for p in sorted((ROOT / package).rglob("*.py"))}


def _resolve(name: str, modules: dict[str, Path]) -> str:
    """The longest prefix of dotted ``name`` that is a module (``name`` may end in an attribute)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return name


def module_imports(name: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    """Every import in the module (at any depth of the syntax tree), resolved to module names.

    ``from a.b import c`` imports module ``a.b.c`` when that is a module, else ``a.b``; relative
    imports are resolved against the module's package. Names outside ``modules`` stay as written
    (``from typing import TYPE_CHECKING`` gives ``typing.TYPE_CHECKING``).
    """
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [_resolve(a.name, modules) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [_resolve(f"{base}.{a.name}", modules) for a in node.names]
        else:
            continue
        found += [Import(name, t, path, node.lineno) for t in dict.fromkeys(targets)]
    return found


def layer_of(module: str) -> int | None:
    """Index in ``LAYERS`` of the longest entry that is ``module`` or a package above it; the
    package root ``ovmap`` matches only itself. None when no entry matches."""
    best, best_len = None, -1
    for i, layer in enumerate(LAYERS):
        for entry in layer:
            matches = module == entry or (entry != "ovmap" and module.startswith(entry + "."))
            if matches and len(entry) > best_len:
                best, best_len = i, len(entry)
    return best


def _is_ovmap(module: str) -> bool:
    return module == "ovmap" or module.startswith("ovmap.")


def _graph() -> tuple[dict[str, Path], list[Import]]:
    modules = package_modules("ovmap")
    edges = [e for m, p in modules.items() for e in module_imports(m, p, modules)]
    return modules, [e for e in edges if _is_ovmap(e.target)]


def _cycles(modules: list[str], edges: list[Import]) -> list[list[str]]:
    """Strongly connected components of more than one module (or importing itself), each as
    its modules sorted (Tarjan's algorithm, iterative)."""
    succ: dict[str, list[str]] = {m: [] for m in modules}
    for e in edges:
        if e.target in succ:
            succ[e.source].append(e.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    for root in modules:
        if root in index:
            continue
        work = [(root, iter(succ[root]))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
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
                    if len(component) > 1 or node in succ[node]:
                        out.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(succ[child])))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return out


def layer_lines() -> list[str]:
    """The layers as numbered Markdown lines, bottom first (README's Layout section shows them)."""
    return [f"{i}. " + ", ".join(f"`{m}`" for m in layer) for i, layer in enumerate(LAYERS)]


def _layer_name(i: int) -> str:
    return f"layer {i} ({', '.join(LAYERS[i])})"


def test_every_module_has_a_layer():
    modules, _ = _graph()
    missing = sorted(m for m in modules if layer_of(m) is None)
    assert not missing, f"modules in no layer of tests/test_layers.py::LAYERS: {missing}"


def test_no_module_imports_a_higher_layer():
    _, edges = _graph()
    wrong = []
    for e in edges:
        src, dst = layer_of(e.source), layer_of(e.target)
        if src is not None and dst is not None and dst > src:
            wrong.append(f"{e.where()}, of {_layer_name(dst)} above its {_layer_name(src)}")
    assert not wrong, "imports that run up the layers:\n" + "\n".join(wrong)


def test_no_import_cycles():
    modules, edges = _graph()
    cycles = _cycles(list(modules), edges)
    lines = []
    for component in cycles:
        inside = set(component)
        lines.append(" ↔ ".join(component))
        lines += [f"    {e.where()}" for e in edges if e.source in inside and e.target in inside]
    assert not cycles, "import cycles:\n" + "\n".join(lines)


def test_eval_imports_nothing_of_ovmap():
    modules = package_modules("eval")
    wrong = [
        e.where()
        for m, p in modules.items()
        for e in module_imports(m, p, modules)
        if _is_ovmap(e.target)
    ]
    assert not wrong, "eval must not import ovmap:\n" + "\n".join(wrong)


def _index(entry: str) -> int:
    return next(i for i, layer in enumerate(LAYERS) if entry in layer)


@pytest.mark.parametrize(
    ("module", "entry"),
    [
        ("ovmap", "ovmap"),
        ("ovmap.errors", "ovmap.errors"),
        ("ovmap.ops.camera", "ovmap.ops"),
        ("ovmap.synthetic.segmenter", "ovmap.synthetic"),
        ("ovmap.run_folder", "ovmap.run_folder"),
        ("ovmap.testing.writers", "ovmap.testing"),
        ("ovmapx", None),
        ("ovmap.nowhere", None),
        ("numpy", None),
    ],
)
def test_layer_of(module, entry):
    """A module takes the layer of its longest listed prefix; the root matches only itself."""
    assert layer_of(module) == (None if entry is None else _index(entry))


def test_readme_lists_the_layers():
    """README's Layout section states the layers as ``LAYERS`` does (python tests/test_layers.py
    prints them)."""
    readme = (ROOT / "README.md").read_text()
    missing = [line for line in layer_lines() if line not in readme.splitlines()]
    assert not missing, f"README.md does not list these layers of tests/test_layers.py: {missing}"


def test_every_kind_of_import_is_seen(tmp_path):
    """Top-level, in a function, under TYPE_CHECKING, relative, and ``from pkg import module``."""
    src = tmp_path / "mod.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "import ovmap.ops.camera\n"
        "from ovmap.data import types\n"
        "from ovmap.data.types import Frame\n"
        "from .. import map\n"
        "if TYPE_CHECKING:\n"
        "    from ovmap.query import QueryHit\n"
        "def f():\n"
        "    from ovmap.run import main\n"
    )
    modules = package_modules("ovmap")
    got = [(e.target, e.line) for e in module_imports("ovmap.stages.mod", src, modules)]
    assert got == [
        ("typing.TYPE_CHECKING", 1),
        ("ovmap.ops.camera", 2),
        ("ovmap.data.types", 3),
        ("ovmap.data.types", 4),
        ("ovmap.map", 5),
        ("ovmap.query", 7),
        ("ovmap.run", 9),
    ]


def test_cycles_found():
    p = Path(__file__)
    edges = [Import(a, b, p, 1) for a, b in [("a", "b"), ("b", "c"), ("c", "a"), ("d", "a")]]
    edges.append(Import("e", "e", p, 1))
    assert _cycles(["a", "b", "c", "d", "e"], edges) == [["a", "b", "c"], ["e"]]


if __name__ == "__main__":
    sys.stdout.write("\n".join(layer_lines()) + "\n")
