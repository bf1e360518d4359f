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


# --- the plugin: a folder per family, LeRobot's three files per type --------------------------------------------
PLUGIN = PACKAGES["lerobot_policy_vla_ext"]
FAMILY_TYPES = {
    "pi": ["vla_ext_pi0", "vla_ext_pi05", "vla_ext_pi0fast"],
    "gf_vla": ["gf_vla"],
    "swol": ["swol_pi0", "swol_pi05", "swol_pi0fast", "swol_oft"],
    "oft": ["vla_ext_oft"],
    "mvp": ["mvp"],
}
SHARED = {"pi": ["pi_common", "pi_processors"], "swol": ["swol_common"]}


def test_each_family_has_its_folder_with_its_types_files_and_a_readme():
    assert sorted(p.name for p in PLUGIN.glob("*.py")) == ["__init__.py", "_moved.py"]  # nothing left flat
    assert sorted(p.name for p in PLUGIN.iterdir() if p.is_dir() and p.name != "__pycache__") == sorted(FAMILY_TYPES)
    for family, types in FAMILY_TYPES.items():
        folder = PLUGIN / family
        files = {f"{kind}_{name}.py" for name in types for kind in ("configuration", "modeling", "processor")}
        files |= {f"{name}.py" for name in SHARED.get(family, [])} | {"__init__.py"}
        assert {p.name for p in folder.glob("*.py")} == files, family
        readme = (folder / "README.md").read_text()
        assert all(f"`{name}`" in readme for name in types) and ".json" in readme, family  # its types and presets


def test_every_type_registers_from_the_one_import_and_its_processors_are_its_configs_siblings():
    """LeRobot 0.7 looks for a type's processor module beside its configuration module."""
    import importlib

    import lerobot_policy_vla_ext
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    for family, types in FAMILY_TYPES.items():
        for name in types:
            config_class = PreTrainedConfig.get_choice_class(name)
            assert config_class.__module__ == f"lerobot_policy_vla_ext.{family}.configuration_{name}"
            assert get_policy_class(name).__module__ == f"lerobot_policy_vla_ext.{family}.modeling_{name}"
            processors = importlib.import_module(config_class.__module__.replace(".configuration_", ".processor_"))
            assert hasattr(processors, f"make_{name}_pre_post_processors")
    for name in lerobot_policy_vla_ext.__all__:  # the public names, from the package as before
        assert getattr(lerobot_policy_vla_ext, name).__name__ == name


def test_the_0_2_0_module_paths_import_the_moved_modules():
    import importlib

    from lerobot_policy_vla_ext._moved import MOVED

    for name, family in MOVED.items():
        old = importlib.import_module(f"lerobot_policy_vla_ext.{name}")
        assert old is importlib.import_module(f"lerobot_policy_vla_ext.{family}.{name}")
        assert old.__spec__.name == old.__name__ == f"lerobot_policy_vla_ext.{family}.{name}"
    import lerobot_policy_vla_ext
    from lerobot_policy_vla_ext.modeling_gf_vla import GFVLAPolicy  # as 0.2.0's docs wrote it

    assert GFVLAPolicy is lerobot_policy_vla_ext.GFVLAPolicy
