"""The project is one distribution that LeRobot's own plugin discovery imports, with no extra flag."""

import importlib.metadata
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

PLUGIN = "lerobot_policy_vla_ext"


def test_distribution_name_is_the_plugin_module():
    # LeRobot imports a distribution whose metadata Name starts with `lerobot_policy_` by that very name.
    names = {dist.metadata["Name"] for dist in importlib.metadata.distributions()}
    assert PLUGIN in names
    assert importlib.util.find_spec(PLUGIN) is not None
    assert importlib.util.find_spec("lerobot_vla_ext") is not None


def test_installs_exactly_two_non_generic_top_level_packages():
    top_level = importlib.metadata.distribution(PLUGIN).read_text("top_level.txt").split()
    assert sorted(top_level) == ["lerobot_policy_vla_ext", "lerobot_vla_ext"]  # in particular, no bare `policies`


def test_lerobot_discovery_imports_the_plugin_and_registers_env_type():
    # A fresh interpreter, as in lerobot-train/lerobot-eval: before discovery our env type is unknown,
    # after it the plugin module is imported (without error: LeRobot would only log one) and registered.
    code = f"""
import logging, sys
records = []
class Keep(logging.Handler):
    def emit(self, record): records.append(record)
logging.getLogger().addHandler(Keep()); logging.getLogger().setLevel(logging.INFO)
from lerobot.envs.configs import EnvConfig
assert "vla_ext_metaworld" not in EnvConfig.get_known_choices()
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
failed = [r.getMessage() for r in records if r.levelno >= logging.ERROR]
assert not failed, failed
assert any("Imported third-party plugin: {PLUGIN}" in r.getMessage() for r in records)
assert "{PLUGIN}" in sys.modules
assert "vla_ext_metaworld" in EnvConfig.get_known_choices()
print("ok")
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().endswith("ok")


ROOT = Path(__file__).resolve().parents[1]


def _build(kind: str, out: Path) -> Path:
    """The project's wheel or sdist, built offline with the environment's setuptools (no build isolation), from
    a copy of the source tree (setuptools writes build/ and egg-info beside the sources; the checkout stays
    untouched)."""
    import shutil

    source = out / "source"
    ignore = shutil.ignore_patterns(
        ".venv", ".git", "build", "dist", "outputs", "*.egg-info", "__pycache__", ".*_cache"
    )
    shutil.copytree(ROOT, source, symlinks=True, ignore=ignore)
    code = f"import sys; from setuptools import build_meta as b; sys.stdout.write(b.build_{kind}({str(out)!r}))"
    result = subprocess.run([sys.executable, "-c", code], cwd=source, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return out / result.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory) -> tuple[Path, str]:
    """The wheel in a fresh venv: (venv, its site-packages). The venv gets its dependencies from this
    environment's site-packages (a path in a .pth file, which does not run this environment's editable-install
    hook), so only the wheel provides our two packages; installing torch and LeRobot again would test pip, not
    us. LeRobot's console scripts are written for the venv's python, as pip writes them when it installs
    LeRobot there."""
    import sysconfig
    import zipfile

    tmp_path = tmp_path_factory.mktemp("wheel")
    wheel = _build("wheel", tmp_path / "dist")
    names = zipfile.ZipFile(wheel).namelist()
    assert "lerobot_vla_ext/configs/gf_vla_libero.json" in names and any(n.endswith("/licenses/LICENSE") for n in names)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True, cwd=tmp_path).stdout.strip()  # fmt: skip
    (Path(site) / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
                    "-q", str(wheel)], check=True, timeout=600)  # fmt: skip
    for script, module in (("lerobot-train", "lerobot_train"), ("lerobot-eval", "lerobot_eval")):
        shim = venv / "bin" / script
        shim.write_text(
            f"#!{python}\nimport sys\nfrom lerobot.scripts.{module} import main\n"
            "if __name__ == '__main__':\n    sys.exit(main())\n"
        )  # as pip writes them (spawned workers)
        shim.chmod(0o755)
    return venv, site


@pytest.mark.slow
def test_the_wheel_installs_and_runs_as_the_checkout(tmp_path, synthetic_dataset, wheel_venv):
    """The wheel in a fresh venv (every command run outside the checkout): configs as package data, the console
    scripts, LeRobot's plugin discovery and a packaged config through lerobot-train."""
    venv, site = wheel_venv
    python = venv / "bin" / "python"
    where = subprocess.run([str(python), "-c", "import lerobot_vla_ext, lerobot_policy_vla_ext as p; "
                            "print(lerobot_vla_ext.__file__); print(p.__file__)"],
                           capture_output=True, text=True, check=True, cwd=tmp_path).stdout.split()  # fmt: skip
    assert all(path.startswith(site) for path in where), where  # the wheel's copies, not the checkout
    config = subprocess.run([str(venv / "bin" / "lerobot-vla-configs"), "act_metaworld_cpu.json"],
                            capture_output=True, text=True, check=True, cwd=tmp_path).stdout.strip()  # fmt: skip
    assert config.startswith(site)
    helped = subprocess.run([str(venv / "bin" / "lerobot-vla-main"), "--help"], capture_output=True, cwd=tmp_path)
    assert helped.returncode == 0
    discovery = (
        "from lerobot.utils.import_utils import register_third_party_plugins as r; r(); "
        "from lerobot.configs import PreTrainedConfig as C; print(C.get_choice_class('gf_vla').__module__)"
    )
    found = subprocess.run([str(python), "-c", discovery], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert found.returncode == 0 and found.stdout.strip().endswith("configuration_gf_vla"), found.stderr[-2000:]
    train = subprocess.run(
        [str(python), "-m", "lerobot.scripts.lerobot_train", f"--config_path={config}", "--dataset.repo_id=local/x",
         f"--dataset.root={synthetic_dataset.root}", "--steps=2", "--batch_size=2", "--num_workers=0",
         "--policy.device=cpu", "--trackio.enable=false", f"--output_dir={tmp_path / 'train'}", "--env_eval_freq=0"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "HF_HUB_OFFLINE": "1"}, cwd=tmp_path,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]


def readme_block(start: str, language: str, page: Path = ROOT / "README.md") -> str:
    """The first ```language block of `page` (the README) after the line starting with `start`."""
    text = page.read_text()
    after = text[text.index(start) :]
    return after.split(f"```{language}\n", 1)[1].split("```", 1)[0]


@pytest.mark.slow
def test_the_readme_quickstart_runs_verbatim_from_the_wheel(tmp_path, wheel_venv):
    """The README's quickstart in a fresh venv with the wheel installed (its first two lines, making a venv and
    installing, are what the `wheel_venv` fixture did): every other line runs as written, in a bash shell, to an
    evaluated checkpoint; then the README's Python example acts with that checkpoint."""
    venv, _ = wheel_venv
    lines = readme_block("<!-- quickstart:start", "bash").replace("\\\n", " ").splitlines()
    assert lines[0].startswith("python3.12 -m venv") and lines[1].startswith("pip install -e")
    script = "set -euo pipefail\n" + "\n".join(lines[2:]) + "\n"
    env = {**os.environ, "PATH": f"{venv / 'bin'}:{os.environ['PATH']}", "HF_HUB_OFFLINE": "1"}
    env.pop("VIRTUAL_ENV", None)
    done = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    info = json.loads((tmp_path / "outputs" / "quick_eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and list((tmp_path / "outputs" / "quick_eval" / "videos").rglob("*.mp4"))
    checkpoint = tmp_path / "outputs" / "quick" / "checkpoints" / "000020" / "pretrained_model"
    assert {"config.json", "model.safetensors", "README.md", "policy_preprocessor.json"} <= {
        f.name for f in checkpoint.iterdir()
    }
    example = readme_block("<!-- python-example", "python", ROOT / "docs" / "usage.md")
    acted = subprocess.run([str(venv / "bin" / "python"), "-c", example], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    assert acted.returncode == 0 and acted.stdout.strip().endswith("gf_vla (1, 4)"), acted.stderr[-3000:]


def test_the_sdist_holds_what_its_tests_need(tmp_path):
    import tarfile

    sdist = _build("sdist", tmp_path)
    names = {name.split("/", 1)[1] for name in tarfile.open(sdist).getnames() if "/" in name}
    needed = (
        "LICENSE",
        "tests/conftest.py",
        "tests/hub_fixtures.py",
        "lerobot_vla_ext/configs/gf_vla_libero.json",
        "scripts/setup.sh",
        "scripts/test.sh",
        ".ci/run",
        "docker/Dockerfile.hf-jobs",
    )
    for name in needed:
        assert name in names, name


def test_the_core_works_without_the_extras_and_names_the_one_to_install():
    """With MetaWorld, diffusers and matplotlib hidden (as in an install without extras): the
    plugin imports and registers every type, and what needs an extra says which one."""
    code = """
import sys
for name in ("metaworld", "diffusers", "matplotlib"):
    sys.modules[name] = None  # find_spec says None, import raises: as when not installed
import lerobot_policy_vla_ext
from lerobot.configs import PreTrainedConfig
assert {"gf_vla", "swol_pi0", "mvp"} <= set(PreTrainedConfig.get_known_choices())
from lerobot_policy_vla_ext import GFVLAPolicy
for load, extra in ((lambda: __import__("lerobot_policy_vla_ext.mvp.modeling_mvp"), "mvp"),
                    (lambda: __import__("lerobot_vla_ext.envs.metaworld_gym"), "metaworld")):
    try:
        load()
    except ImportError as error:
        assert f"[{extra}]'" in str(error) and "pip install " in str(error), error  # from where we came
    else:
        raise AssertionError(extra)
print("ok")
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-3000:]
