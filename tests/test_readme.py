"""The README a user reads first: at most 200 lines, its links resolve, and every command it shows is run by a
test (the quickstart in tests/test_packaging.py, the fine-tuning steps here)."""

from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path

import pytest
from conftest import BIN, MW_HEIGHT, MW_TASK, MW_WIDTH, PI_TINY_FLAGS, save_pi_checkpoint

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
# Commands of the README outside the quickstart and fine-tuning blocks, and the test that runs each.
RUN_ELSEWHERE = {
    "scripts/main.sh": "tests/test_main_job.py (lerobot-vla-main, which the script execs after its set-up)",
    "scripts/test.sh": ".ci/run (CI runs exactly this command)",
    'pip install -e ".[all]"': "scripts/setup.sh (every CI run installs the checkout so, with [test] too)",
    "pip install build && python -m build": "tests/test_packaging.py (builds the wheel, installs it in a fresh venv)",
}


def _blocks(text: str, language: str = "bash") -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", text, flags=re.S)


def _block_after(marker: str) -> str:
    text = README.read_text()
    return _blocks(text[text.index(marker) :])[0]


def _commands(block: str) -> list[str]:
    """The block's commands, continuation lines joined, comments and blank lines left out."""
    joined = block.replace("\\\n", " ")
    return [line.split("  #")[0].strip() for line in joined.splitlines() if line.strip() and not line.startswith("#")]


def test_the_readme_is_short_and_its_links_resolve():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    for target in re.findall(r"\]\(([^)]+)\)", text):
        if target.startswith("http"):
            continue
        path, _, anchor = target.partition("#")
        assert (ROOT / path).exists(), target
        if anchor and path.endswith(".md"):
            headings = re.findall(r"^#+ (.*)$", (ROOT / path).read_text(), flags=re.M)
            slugs = {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in headings}
            assert anchor in slugs, target


def test_every_command_in_the_readme_is_run_by_a_test():
    text = README.read_text()
    tested = {_block_after("<!-- quickstart:start"), _block_after("<!-- finetune:start")}
    for block in _blocks(text):
        if block in tested:
            continue
        for command in _commands(block):
            assert any(command.startswith(known) for known in RUN_ELSEWHERE), f"no test runs: {command}"


@pytest.mark.slow
def test_the_readme_fine_tuning_steps_run(metaworld_dataset, tmp_path):
    """Steps 2-4 as written, with what cannot be here replaced: the hub base by a tiny pi0.5 checkpoint (and the
    tiny sizes that go with it), the hub dataset by the local MetaWorld one, 30,000 steps by 2, and the eval by
    two short episodes at the data's size. Step 5 (the upload) needs the hub: the folder it names is checked."""
    base = save_pi_checkpoint("vla_ext_pi05", metaworld_dataset, tmp_path / "pi05_base")
    replace = {"lerobot/pi05_base": str(base), "<you>/<dataset>": "local/metaworld", "--steps=30000": "--steps=2",
               "--eval.n_episodes=10": "--eval.n_episodes=2", "button-press-v3": MW_TASK}  # fmt: skip
    tiny = [f for f in PI_TINY_FLAGS if not f.startswith("--policy.device")]
    extra = {
        "lerobot-train": [*tiny, f"--dataset.root={metaworld_dataset.root}", "--batch_size=2", "--num_workers=0",
                          "--save_freq=2", "--trackio.enable=false", "--peft.r=4"],
        "lerobot-eval": [f"--env.observation_height={MW_HEIGHT}", f"--env.observation_width={MW_WIDTH}",
                         "--env.episode_length=6"],
    }  # fmt: skip
    commands = _commands(_block_after("<!-- finetune:start"))
    assert [c.split()[0] for c in commands] == ["lerobot-vla-configs", "lerobot-train", "lerobot-eval", "hf"]
    for command in commands[:-1]:
        for old, new in replace.items():
            command = command.replace(old, new)
        words = shlex.split(command)
        words = [str(BIN / words[0]), *words[1:], *extra.get(words[0], [])]
        done = subprocess.run(words, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"{command}\n{done.stderr[-3000:]}"
        if words[0].endswith("lerobot-vla-configs"):
            assert "gf_vla_libero.json" in done.stdout
    checkpoint = tmp_path / "outputs" / "gf_vla_mine" / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "adapter_config.json").is_file()  # LoRA: the adapter, with its base named
    assert (tmp_path / "outputs" / "gf_vla_mine_eval" / "eval_info.json").is_file()
    assert shlex.split(commands[-1])[-1] == "outputs/gf_vla_mine/checkpoints/last/pretrained_model"
