"""Write the generated part of docs/architecture.md: which project module imports which, from the code.

    python scripts/gen_architecture.py          # rewrite the marked section of docs/architecture.md
    python scripts/gen_architecture.py --check  # exit 1 if the section, circles or arrows are wrong

Imports are read with `ast`, so lazy imports inside functions count as arrows too; imports under
`if TYPE_CHECKING:` do not (they never run). Only the part between the two markers is written; the rest
of the document stays hand-written. tests/test_architecture.py runs the same checks.
"""

from __future__ import annotations

import argparse
import ast
import functools
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from hett_uav.io import atomic_write  # noqa: E402

DOC = REPO / "docs" / "architecture.md"
ROOTS = ("hett_uav", "sim_bridge")
BEGIN = "<!-- BEGIN GENERATED: module imports (scripts/gen_architecture.py; do not edit by hand) -->"
END = "<!-- END GENERATED: module imports -->"
#: Layers (packages) and the layers they must never import.
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "hett_uav.onboard": ("sim_bridge",),
    "hett_uav.citynav": ("hett_uav.policy", "hett_uav.onboard", "sim_bridge"),
    "hett_uav.policy": ("hett_uav.onboard", "sim_bridge"),
    "sim_bridge": ("hett_uav.policy", "hett_uav.onboard"),
    "hett_uav.errors": ("hett_uav.citynav", "hett_uav.policy", "hett_uav.onboard", "sim_bridge"),
    "hett_uav.io": ("hett_uav.citynav", "hett_uav.policy", "hett_uav.onboard", "sim_bridge"),
    "hett_uav.wire": ("hett_uav.citynav", "hett_uav.policy", "hett_uav.onboard", "sim_bridge"),
    "hett_uav.px4": ("hett_uav.citynav", "hett_uav.policy", "hett_uav.onboard", "sim_bridge"),
}


def module_files(repo: Path = REPO) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project packages."""
    out = {}
    for root in ROOTS:
        for path in sorted((repo / root).rglob("*.py")):
            parts = list(path.relative_to(repo).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _imported_names(tree: ast.AST, module: str, is_package: bool) -> list[str]:
    """Every dotted name an import statement asks for: `from a import b` gives `a.b` (which resolves
    to `a` when `b` is not a module)."""
    names: list[str] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_package else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            names.extend(f"{base}.{alias.name}" for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return names


def import_graph(repo: Path = REPO) -> dict[str, set[str]]:
    """Module -> the project modules it imports (the longest known module each import names; cached)."""
    return _import_graph(Path(repo).resolve())


@functools.lru_cache(maxsize=8)
def _import_graph(repo: Path) -> dict[str, set[str]]:
    files = module_files(repo)
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        deps: set[str] = set()
        for name in _imported_names(tree, module, path.name == "__init__.py"):
            parts = name.split(".")
            while parts and ".".join(parts) not in files:
                parts.pop()
            target = ".".join(parts)
            if target and target != module and not module.startswith(target + "."):
                deps.add(target)
        graph[module] = deps
    return graph


def layer_of(module: str) -> str:
    """The layer a module belongs to: hett_uav's subpackages and top-level modules, and sim_bridge."""
    parts = module.split(".")
    if parts[0] == "sim_bridge":
        return "sim_bridge"
    return ".".join(parts[:2])


def layer_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for module, deps in graph.items():
        src = layer_of(module)
        out.setdefault(src, set()).update(layer_of(d) for d in deps if layer_of(d) != src)
    return out


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10000))
    for v in sorted(graph):
        if v not in index:
            strong(v)
    return sorted(found)


def forbidden_arrows(graph: dict[str, set[str]]) -> list[str]:
    """'module -> module' for every import that crosses a forbidden layer boundary."""
    bad = []
    for module, deps in sorted(graph.items()):
        banned = FORBIDDEN.get(layer_of(module), ())
        for dep in sorted(deps):
            if layer_of(dep) in banned:
                bad.append(f"{module} -> {dep}")
    return bad


def _summary(path: Path) -> str:
    """The module docstring's first sentence (its first paragraph, joined, up to '. ')."""
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    para = " ".join(doc.strip().split("\n\n")[0].split())
    head, dot, _ = para.partition(". ")
    return (head + dot.strip()).replace("|", "\\|")


def render(repo: Path = REPO) -> str:
    """The generated section, markers included."""
    graph = import_graph(repo)
    files = module_files(repo)
    layers = layer_graph(graph)
    ids = {name: name.replace(".", "_") for name in layers}
    out = [BEGIN, "", "### Layers and their imports (generated)", "",
           "Every arrow is an import somewhere in the layer's code (lazy imports inside functions included; "
           "imports under `if TYPE_CHECKING:` left out).", "", "```mermaid", "graph LR"]
    for src in sorted(layers):
        for dst in sorted(layers[src]):
            out.append(f"    {ids[src]}[{src}] --> {ids[dst]}[{dst}]")
    out += ["```", "", "| layer | imports |", "|---|---|"]
    for src in sorted(layers):
        out.append(f"| `{src}` | {', '.join(f'`{d}`' for d in sorted(layers[src])) or '(nothing of the project)'} |")
    found = circles(graph)
    out += ["", f"Import circles between modules: {len(found) or 'none'}."]
    out += [f"* circle: {' <-> '.join(c)}" for c in found]
    out += ["", "### Modules and the project modules each imports (generated)", "",
            "| module | what | imports |", "|---|---|---|"]
    for module in sorted(graph):
        deps = ", ".join(f"`{d}`" for d in sorted(graph[module]))
        out.append(f"| `{module}` | {_summary(files[module])} | {deps} |")
    out += ["", END]
    return "\n".join(out)


def splice(doc_text: str, section: str) -> str:
    """The document with its generated section replaced (appended at the end when it has none)."""
    if BEGIN in doc_text and END in doc_text:
        head, rest = doc_text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        return head + section + tail
    return doc_text.rstrip("\n") + "\n\n## Module map (generated)\n\n" + section + "\n"


def problems(repo: Path = REPO) -> list[str]:
    """What is wrong: an out-of-date section, an import circle, a forbidden arrow."""
    out = []
    doc = (repo / "docs" / "architecture.md").read_text(encoding="utf-8")
    if splice(doc, render(repo)) != doc:
        out.append("docs/architecture.md: the generated module map is out of date "
                   "(run python scripts/gen_architecture.py)")
    graph = import_graph(repo)
    out += [f"import circle: {' <-> '.join(c)}" for c in circles(graph)]
    out += [f"forbidden import: {a}" for a in forbidden_arrows(graph)]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check; exit 1 on any problem")
    args = parser.parse_args(argv)
    if not args.check:
        doc = DOC.read_text(encoding="utf-8")
        new = splice(doc, render())
        if new != doc:
            with atomic_write(DOC) as f:
                f.write(new)
            print(f"wrote {DOC.relative_to(REPO)}")
    found = problems()
    for p in found:
        print(p, file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
