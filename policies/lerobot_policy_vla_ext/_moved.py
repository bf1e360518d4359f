"""The modules' 0.2.0 paths, from before the folder per family: `import lerobot_policy_vla_ext.modeling_gf_vla`
gives `lerobot_policy_vla_ext.gf_vla.modeling_gf_vla` (the very module, under both names), so code written against
0.2.0 keeps working. Saved checkpoints never name a module (config.json names the type, processor JSON the
registered step names), so they need none of this."""

import importlib
import importlib.abc
import importlib.machinery
import importlib.util

PACKAGE = __name__.rpartition(".")[0]
FAMILIES = {"pi": ("pi_common", "pi_processors"), "gf_vla": (), "mvp": (), "oft": (), "swol": ("swol_common",)}
TYPES = {"pi": ("vla_ext_pi0", "vla_ext_pi05", "vla_ext_pi0fast"), "gf_vla": ("gf_vla",), "mvp": ("mvp",),
         "oft": ("vla_ext_oft",), "swol": ("swol_pi0", "swol_pi05", "swol_pi0fast", "swol_oft")}  # fmt: skip
MOVED = {
    **{module: family for family, modules in FAMILIES.items() for module in modules},
    **{f"{kind}_{name}": family for family, names in TYPES.items() for name in names
       for kind in ("configuration", "modeling", "processor")},
}  # fmt: skip


class MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """A finder on `sys.meta_path` that answers the 0.2.0 name of a moved module with the module itself."""

    def __init__(self):
        self.own_specs: dict[str, importlib.machinery.ModuleSpec] = {}

    def find_spec(self, fullname: str, path=None, target=None):
        package, _, name = fullname.rpartition(".")
        if package != PACKAGE or name not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        name = spec.name.rpartition(".")[2]
        module = importlib.import_module(f"{PACKAGE}.{MOVED[name]}.{name}")
        self.own_specs[module.__name__] = module.__spec__  # the import system sets the alias's spec next: restored
        return module

    def exec_module(self, module) -> None:
        module.__spec__ = self.own_specs[module.__name__]
