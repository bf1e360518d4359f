"""The layers point one way: the core library never imports the plugin or the tools, and no module imports
itself back through others (no import circles). Read from the source with `ast`, so nothing is executed."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {
    "lerobot_vla_ext": ROOT / "lerobot_vla_ext",
    "lerobot_policy_vla_ext": ROOT / "policies" / "lerobot_policy_vla_ext",
}


def _module_name(path: Path) -> str:
    for package, folder in PACKAGES.items():
        if path.is_relative_to(folder):
            parts = [package, *path.relative_to(folder).with_suffix("").parts]
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    raise ValueError(path)


def _imports(path: Path) -> set[str]:
    """Modules of ours that `path` imports (at any depth of the file, functions included)."""
    module, found = _module_name(path), set()
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return {name for name in found if name.split(".")[0] in PACKAGES}


def _graph() -> dict[str, set[str]]:
    files = [p for folder in PACKAGES.values() for p in folder.rglob("*.py")]
    modules = {_module_name(p): p for p in files}
    return {name: {m for m in _imports(path) if m in modules and m != name} for name, path in modules.items()}


def _is_core(module: str) -> bool:
    return module.startswith("lerobot_vla_ext") and not module.startswith("lerobot_vla_ext.tools")


def test_the_core_imports_neither_the_plugin_nor_the_tools():
    graph = _graph()
    wrong = {
        module: sorted(m for m in targets if not _is_core(m))
        for module, targets in graph.items()
        if _is_core(module) and any(not _is_core(m) for m in targets)
    }
    assert not wrong, f"core modules importing the plugin or the tools: {wrong}"
    plugin = {m: sorted(t for t in ts if t.startswith("lerobot_vla_ext.tools")) for m, ts in graph.items()
              if m.startswith("lerobot_policy_vla_ext")}  # fmt: skip
    assert not any(plugin.values()), f"the plugin imports the tools: {plugin}"


def test_no_import_circles():
    graph = _graph()
    # a package's __init__ importing its own submodules is how a package exposes them, not a circle
    edges = {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in graph.items()}
    circles, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        for target in sorted(edges.get(node, ())):
            if state.get(target) == "open":
                circles.append(stack[stack.index(target) :] + [target] if target in stack else [node, target])
            elif target not in state:
                visit(target, [*stack, target])
        state[node] = "done"

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not circles, f"import circles: {circles}"
