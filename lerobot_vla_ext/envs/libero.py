"""LeRobot's LIBERO env under our env type ``--env.type=vla_ext_libero``.

Everything of LeRobot's ``--env.type=libero`` works unchanged: it is a subclass, and the envs are LeRobot's
(its `libero` simulator integration, which LeRobot 0.7's `make_env` builds from `sim_settings()`). The type
also carries our robustness flags and ``--env.init_state_offset``:

    --env.perturbation.kind=cosine|sine|cosine_sine   images of both cameras and the 8-D state
    --env.action_rotation.mode=z|xyz|uniform          the env executes R_test^T a on [dx, dy, dz, rotvec, gripper]
    --env.init_state_offset=K                         episode k starts from LIBERO's initial state K + k, not k

On LeRobot 0.6 they wrapped each sub-env through the `env_cls` hook of LeRobot's `create_libero_envs`. LeRobot
0.7 builds LIBERO's sub-envs inside its own integration (`lerobot.sim.integrations.libero.env_fns`) with no
hook for wrappers, and a plugin cannot run LIBERO through the gym integration without losing the sub-env index
that ties episode k to initial state k. Until that is solved, these three flags are refused by name when the
envs are made (LIBERO itself is needed only then); they parse, so saved configs keep loading.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.envs.configs import EnvConfig, LiberoEnvConfig

from lerobot_vla_ext.checks import ConfigError, check_number
from lerobot_vla_ext.envs.common import RobustnessFields

ENV_TYPE = "vla_ext_libero"
INIT_STATES_PER_TASK = 50  # LIBERO's fixed initial states of each task (its benchmark's init files)


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class VlaExtLiberoEnvConfig(RobustnessFields, LiberoEnvConfig):
    """LeRobot's `LiberoEnvConfig` plus `perturbation`, `action_rotation` (both off by default) and
    `init_state_offset` (see the module docstring for what LeRobot 0.7 supports of them)."""

    init_state_offset: int = field(
        default=0,
        metadata={
            "help": "The first of LIBERO's fixed initial states the episodes start from: episode k of a task starts "
            f"from state init_state_offset + k (LeRobot's own order, 0, 1, 2, ... at 0; states are taken modulo the "
            f"task's {INIT_STATES_PER_TASK}). For evaluating on the states a dataset was made from (lerobot-vla-data "
            "libero takes 49, 48, ...), e.g. 40 with 10 episodes for states 40-49. Not available on LeRobot 0.7 yet."
        },
    )

    def __post_init__(self):
        super().__post_init__()
        check_number("--env.init_state_offset", self.init_state_offset, 0, INIT_STATES_PER_TASK - 1, integer=True)

    def sim_settings(self) -> dict[str, Any]:
        """LeRobot's LIBERO settings, after refusing the options its integration cannot apply (module docstring)."""
        unsupported = [
            f"--env.perturbation.kind={self.perturbation.kind!r}" if self.perturbation.active else "",
            f"--env.action_rotation.mode={self.action_rotation.mode!r}" if self.action_rotation.active else "",
            f"--env.init_state_offset={self.init_state_offset}" if self.init_state_offset else "",
        ]
        unsupported = [flag for flag in unsupported if flag]
        if unsupported:
            raise ConfigError(
                f"{', '.join(unsupported)}: `--env.type={ENV_TYPE}` cannot apply this on LeRobot 0.7, whose LIBERO "
                "integration builds its sub-envs without a wrapper hook; leave it at its default (off / 0)."
            )
        check_suites(self.task, self.task_ids)
        return super().sim_settings() | {"type": "libero"}  # LeRobot's integration (its `type` would be ours)


def check_suites(task: str, task_ids: list[int] | None) -> None:
    """`--env.task` (a comma list of LIBERO suites) and `--env.task_ids` checked against the installed LIBERO
    before any env is built: a ConfigError naming the flag, the value and what is valid (LeRobot's integration
    checks the same, as a traceback from inside its env factory)."""
    from lerobot_vla_ext.checks import require_extra

    require_extra("libero", "libero", "`--env.type=vla_ext_libero`")
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    names = [name.strip() for name in str(task).split(",") if name.strip()]
    unknown = [name for name in names if name not in suites]
    if unknown or not names:
        raise ConfigError(f"`--env.task`={task!r}: unknown LIBERO suite {unknown or names}; valid: {sorted(suites)}.")
    for name in names:
        count = suites[name]().n_tasks
        if bad := sorted(t for t in task_ids or () if not 0 <= int(t) < count):
            raise ConfigError(f"`--env.task_ids`={task_ids}: {bad} out of range for {name} (tasks 0-{count - 1}).")
