"""What the main job trains and how it evaluates: runs, evaluation conditions, mode defaults."""

from __future__ import annotations

import json
from dataclasses import dataclass


@dataclass(frozen=True)
class Run:
    """One lerobot-train run: a config of configs/ plus flags, on one suite's dataset."""

    name: str
    label: str
    config: str
    dataset: str  # a key of SUITES
    flags: tuple[str, ...] = ()
    # Seconds per training step of one lerobot-train process at the configs' batch size 16 and 64 px, two
    # processes at a time on a 2-core CPU (one thread each; measured: PI05 0.69, GF-VLA 0.74 on button-press).
    train_step_s: float = 0.7
    fast_tokenizer: bool = False  # pi0-FAST types: trained with a FAST tokenizer the job fits on the dataset
    # The run this one is compared with in the report's paired table, when the job ran it: a method's own base
    # (SWOL on PI0 against PI0, not against the first run of the table), or the arm an ablation takes away from.
    base: str | None = None

    def policy_config(self) -> dict:
        """The `policy` section of its packaged config (lerobot_vla_ext/configs/, from a checkout or a wheel)."""
        from lerobot_vla_ext.tools.train_configs import config_dir

        return json.loads((config_dir() / self.config).read_text())["policy"]

    def takes(self, flag: str) -> bool:
        """Whether its policy type has the field a `--policy.<field>[.sub]=...` flag sets (other flags: True)."""
        if not flag.startswith("--policy."):
            return True
        from dataclasses import fields

        import lerobot_policy_vla_ext  # noqa: F401  (registers our policy types)
        from lerobot.configs.policies import PreTrainedConfig

        name = flag.removeprefix("--policy.").split("=", 1)[0].split(".", 1)[0]
        if name in ("path", "type"):  # draccus's own choice flags, not fields
            return True
        return name in {f.name for f in fields(PreTrainedConfig.get_choice_class(self.policy_config()["type"]))}


@dataclass(frozen=True)
class Trial:
    """One training of a run with one seed. `name` keys its folder (train/<name>), results and curves: the
    run's name for the job's own --seed, `<run>-seed<k>` for the other --train-seeds, so adding seeds to a
    finished job reuses what it trained."""

    run: Run
    seed: int
    name: str


@dataclass(frozen=True)
class Condition:
    """One evaluation setting: lerobot-eval flags added to every run's evaluation."""

    name: str
    label: str
    flags: tuple[str, ...] = ()


MVP_CPU = "mvp_memory_cue_cpu.json"  # MVP's CPU preset (cnn_tiny + llama_mini, DiT 64 x 2)
MVP_STEP_S = 0.33  # its step, two at a time (1,200 steps in 6.5 min each, docs/results/mvp_memory.md)


def mvp_run(name: str, label: str, dataset: str, *flags: str, base: str | None = None) -> Run:
    return Run(name, label, MVP_CPU, dataset, flags, train_step_s=MVP_STEP_S, base=base)


RUNS = {
    run.name: run
    for run in [
        Run("pi05", "PI05 (base)", "vla_ext_pi05_tiny_cpu.json", "metaworld"),
        Run("gf_vla", "GF-VLA", "gf_vla_tiny_cpu.json", "metaworld", train_step_s=0.75, base="pi05"),
        Run("gf_vla_layer0", "GF-VLA, gate at layer 0", "gf_vla_tiny_cpu.json", "metaworld",
            ("--policy.gate_layer=0",), train_step_s=0.75, base="pi05"),
        Run("gf_vla_fixed", "GF-VLA, fixed gate 0.5", "gf_vla_tiny_cpu.json", "metaworld",
            ("--policy.gate_mode=fixed",), train_step_s=0.75, base="pi05"),
        Run("gf_vla_random", "GF-VLA, random gate", "gf_vla_tiny_cpu.json", "metaworld",
            ("--policy.gate_mode=random",), train_step_s=0.75, base="pi05"),
        Run("gf_vla_raw", "GF-VLA, raw H (gate_input_norm=none)", "gf_vla_tiny_cpu.json", "metaworld",
            ("--policy.gate_input_norm=none",), train_step_s=0.75, base="pi05"),
        Run("gf_vla_authors", "GF-VLA, the authors' reading (suffix gate, action encoder, stop-gradient)",
            "gf_vla_authors_tiny_cpu.json", "metaworld", train_step_s=0.75, base="pi05"),
        Run("swol_pi05", "SWOL on PI05", "swol_pi05_tiny_cpu.json", "metaworld", train_step_s=0.9, base="pi05"),
        Run("pi0", "PI0 (base)", "vla_ext_pi0_tiny_cpu.json", "metaworld"),
        Run("swol_pi0", "SWOL on PI0", "swol_pi0_tiny_cpu.json", "metaworld", train_step_s=0.75, base="pi0"),
        Run("pi0fast", "PI0-FAST (base)", "vla_ext_pi0fast_tiny_cpu.json", "metaworld", fast_tokenizer=True),
        Run("swol_pi0fast", "SWOL on PI0-FAST", "swol_pi0fast_tiny_cpu.json", "metaworld", train_step_s=0.9,
            fast_tokenizer=True, base="pi0fast"),
        Run("oft", "OpenVLA-OFT-style (base)", "vla_ext_oft_tiny_cpu.json", "metaworld"),
        Run("swol_oft", "SWOL on OFT", "swol_oft_tiny_cpu.json", "metaworld", base="oft"),
        mvp_run("mvp_k8", "MVP K=8", "metaworld", "--policy.history_length=8", base="mvp_k0"),
        mvp_run("mvp_k0", "MVP K=0 (no memory)", "metaworld", "--policy.history_length=0"),
        Run("libero_pi05", "PI05 (base)", "vla_ext_pi05_tiny_cpu.json", "libero_object"),
        Run("libero_gf_vla", "GF-VLA", "gf_vla_tiny_cpu.json", "libero_object", base="libero_pi05"),
        Run("libero_gf_vla_layer0", "GF-VLA, gate at layer 0", "gf_vla_tiny_cpu.json", "libero_object",
            ("--policy.gate_layer=0",), base="libero_pi05"),
        Run("libero_gf_vla_fixed", "GF-VLA, fixed gate 0.5", "gf_vla_tiny_cpu.json", "libero_object",
            ("--policy.gate_mode=fixed",), base="libero_pi05"),
        Run("libero_gf_vla_random", "GF-VLA, random gate", "gf_vla_tiny_cpu.json", "libero_object",
            ("--policy.gate_mode=random",), base="libero_pi05"),
        mvp_run("cue_mvp_k8", "MVP K=8 (memory task)", "memory_cue", "--policy.history_length=8",
                base="cue_mvp_k0"),
        mvp_run("cue_mvp_k0", "MVP K=0 (memory task)", "memory_cue", "--policy.history_length=0"),
        mvp_run("cue_mvp_k8_noso3", "MVP K=8 without SO(3) (memory task)", "memory_cue", "--policy.history_length=8",
                "--policy.so3_mode=off", base="cue_mvp_k8"),
        # memory's effect without the augmentation: paired with K = 8 without SO(3) on the same episodes
        mvp_run("cue_mvp_k0_noso3", "MVP K=0 without SO(3) (memory task)", "memory_cue", "--policy.history_length=0",
                "--policy.so3_mode=off", base="cue_mvp_k8_noso3"),
        # The baseline a LeRobot user would pick instead of MVP: LeRobot 0.7's pi0.5 with its own visual memory
        # (MEM), paired with MVP as its paper trains it (K = 8 with SO(3)). At MVP's image size and chunk; its 3
        # frames 4 apart reach back 8 frames as K = 8 does, past the 3-step cue; both SigLIP layers attend across
        # frames (at the default every 4th, the 2-layer tiny tower would have none).
        Run("cue_pi05_mem", "PI05 with LeRobot's visual memory (memory task)", "vla_ext_pi05_tiny_cpu.json",
            "memory_cue", ("--policy.image_resolution=[32,32]", "--policy.chunk_size=4", "--policy.n_action_steps=2",
                           "--policy.use_visual_memory=true", "--policy.memory_frames=3", "--policy.memory_stride=4",
                           "--policy.memory_temporal_attention_every=1"), train_step_s=0.8, base="cue_mvp_k8"),
        # the same pi0.5 without the memory, against it on the same episodes: what the memory itself gives
        Run("cue_pi05", "PI05 without memory (memory task)", "vla_ext_pi05_tiny_cpu.json", "memory_cue",
            ("--policy.image_resolution=[32,32]", "--policy.chunk_size=4", "--policy.n_action_steps=2"),
            train_step_s=0.8, base="cue_pi05_mem"),
    ]
}  # fmt: skip
CORE_RUNS = ("pi05", "gf_vla", "swol_pi05", "mvp_k8", "mvp_k0", "cue_mvp_k8", "cue_mvp_k0")
# GateFlow's Tables 2-3 at small scale on MetaWorld: the base, the transport gate at both readings of where H is
# taken (gate_layer -1: entering the last VLM layer; 0: the token embeddings), and the two control gates
GATEFLOW_RUNS = ("pi05", "gf_vla", "gf_vla_layer0", "gf_vla_fixed", "gf_vla_random")
# GateFlow's Tables 2-3 at small scale on LIBERO-Object, the same five arms as GATEFLOW_RUNS
# (examples/gateflow_libero.sh)
LIBERO_RUNS = ("libero_pi05", "libero_gf_vla", "libero_gf_vla_layer0", "libero_gf_vla_fixed", "libero_gf_vla_random")
# The full mode: where the base learns. On one MetaWorld task the tiny PI05 succeeds after 2,000 steps, so GF-VLA
# (transport, fixed and random gates) and SWOL are compared against a base that works; MVP's memory is compared on
# the memory task, where memory is needed, with SO(3) augmentation (MVP's training) and without it (K = 8 without
# SO(3) is the run in which memory shows: +33 points over K = 0 without it, docs/results/mvp_feedback.md). LIBERO is not
# in it: at the steps a 2-core CPU allows, every LIBERO arm scored 0 (docs/results/gf_vla_libero_small), a table
# that ranks nothing. The quick mode checks every stage of these runs; LIBERO's are left out since LeRobot 0.7:
# a perturbed LIBERO env runs one task per lerobot-eval (lerobot_vla_ext/envs/libero.py), so a LIBERO run of several
# tasks is evaluated with `--conditions=clean` alone (tests/test_libero.py drives LIBERO's train and eval CLIs).
DEFAULT_RUNS = {
    "quick": CORE_RUNS,
    "full": (
        "pi05",
        "gf_vla",
        "gf_vla_fixed",
        "gf_vla_random",
        "swol_pi05",
        "cue_mvp_k8",
        "cue_mvp_k0",
        "cue_mvp_k8_noso3",
    ),
}
CONDITIONS = {
    condition.name: condition
    for condition in [
        Condition("clean", "no perturbation"),
        Condition("cosine", "cosine", ("--env.perturbation.kind=cosine",)),
        Condition("sine", "sine", ("--env.perturbation.kind=sine",)),
        Condition("cosine_sine", "cosine+sine", ("--env.perturbation.kind=cosine_sine",)),
        Condition("rotation", "action rotation z +-45", ("--env.action_rotation.mode=z",)),
        # Not the paper's setting: cosine+sine with the coefficients' spread halved (c_i ~ N(0.01, 0.25)), for
        # tasks where the paper's signal leaves every arm near 0. On drawer-open-v3 this one does too (0-3 of 30
        # episodes per arm and training seed, docs/results/gateflow_metaworld.md).
        Condition(
            "cosine_sine_half",
            "cosine+sine, std 0.25",
            ("--env.perturbation.kind=cosine_sine", "--env.perturbation.std=0.25"),
        ),
        # GF-VLA runs only (a policy flag): refinements from the previous prediction re-noised to t = 0.5
        # (`refinement_start_time`, issue 23) instead of from noise, on the same checkpoint.
        Condition(
            "clean_refine_t05", "no perturbation, refinements from t = 0.5", ("--policy.refinement_start_time=0.5",)
        ),
        Condition(
            "cosine_sine_refine_t05",
            "cosine+sine, refinements from t = 0.5",
            ("--env.perturbation.kind=cosine_sine", "--policy.refinement_start_time=0.5"),
        ),
    ]
}
# The default evaluation: clean and every perturbation (the GF-VLA-only refinement conditions are asked for).
DEFAULT_CONDITIONS = ("clean", "cosine", "sine", "cosine_sine", "rotation")
# LIBERO-Object tasks of the LIBERO runs: all but 1 (cream cheese), which the scripted expert cannot lift
# (docs/results/libero_expert.md). 280 steps is LeRobot's episode limit for libero_object.
LIBERO_TASKS = "0,2,3,4,5,6,7,8,9"
MODES = {
    "quick": dict(tasks="reach-v3", episodes_per_task=4, steps=20, cue_episodes=20, cue_steps=20,
                  eval_episodes=2, eval_episode_length=30, libero_tasks="0", libero_episodes_per_task=1,
                  libero_attempts_per_episode=2, libero_steps=20, libero_eval_episodes=2, libero_episode_length=30,
                  train_jobs=1, eval_jobs=1),
    # button-press-v3: the tiny PI05 preset reaches 85 % there after 2,000 steps on 20 expert episodes (issue 20).
    # LIBERO (only with --runs=libero_*): one 280-step episode costs ~42 s on a 2-core CPU.
    "full": dict(tasks="button-press-v3", episodes_per_task=20, steps=2000, cue_episodes=200, cue_steps=1500,
                 eval_episodes=20, eval_episode_length=150, libero_tasks=LIBERO_TASKS, libero_episodes_per_task=10,
                 libero_attempts_per_episode=2, libero_steps=1000, libero_eval_episodes=2, libero_episode_length=280,
                 train_jobs=2, eval_jobs=2),
}  # fmt: skip
PROCESS_START_S = 15.0  # seconds per Python process started (imports of LeRobot, torch, the simulators)
NOTES = {
    "quick": [
        "Quick mode checks that every stage runs: 20 training steps and 2 evaluation episodes per condition "
        "cannot separate the methods, and its success rates say nothing about them. Use the full mode (or "
        "larger --steps / --eval-episodes) for a comparison.",
    ],
    "full": [
        "Tiny CPU presets (configs/*_tiny_cpu.json, configs/mvp_memory_cue_cpu.json) trained from scratch: these "
        "numbers compare the methods at this scale only, not the papers' pretrained-VLA settings (configs/"
        "gf_vla_libero.json, configs/swol_pi0_paper.json, configs/mvp_finetune_paper.json).",
    ],
}
