"""Several `lerobot-eval` commands in one Python process (the main job evaluates each checkpoint this way).

    python -m lerobot_vla_ext.tools.main_job.eval_batch SPEC.json

SPEC is a JSON list of {"args": [lerobot-eval flags], "output_dir": ..., "log": ...}. Each entry runs
lerobot-eval's own entry point (`lerobot.scripts.lerobot_eval.main`, what the console script calls) with
`args` as its command line and its output sent to `log`; importing LeRobot, torch and the simulators once
instead of once per command saves ~10 s per evaluation on a 2-core CPU. An entry is finished when
`<output_dir>/result.json` exists (LeRobot's eval_info.json, copied atomically once the run succeeded, after
`args.json`, the flags it was run with); finished entries are skipped and a partial output_dir is cleared
before its run.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import sys
import traceback
from pathlib import Path

from lerobot_vla_ext.io import write_text_atomic

RESULT = "result.json"
ARGS = "args.json"  # the lerobot-eval flags of the result beside it


def run_entry(entry: dict) -> None:
    """One lerobot-eval command (see the module docstring); raises if it fails."""
    from lerobot.scripts import lerobot_eval

    output_dir, log_path = Path(entry["output_dir"]), Path(entry["log"])
    if output_dir.exists():
        shutil.rmtree(output_dir)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    argv = ["lerobot-eval", *entry["args"], f"--output_dir={output_dir}"]
    saved_argv = sys.argv
    with open(log_path, "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"$ {' '.join(argv)}", flush=True)
        sys.argv = argv
        try:
            lerobot_eval.main()  # init_logging() inside binds its handler to the redirected stderr
        except BaseException:
            traceback.print_exc(file=log)
            raise
        finally:
            sys.argv = saved_argv
    info = (output_dir / "eval_info.json").read_text()
    json.loads(info)  # complete JSON, or this entry is not finished
    write_text_atomic(output_dir / ARGS, json.dumps(entry["args"]))
    write_text_atomic(output_dir / RESULT, info)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    entries = json.loads(Path(argv[0]).read_text())
    for entry in entries:
        if not (Path(entry["output_dir"]) / RESULT).exists():
            run_entry(entry)
    return 0


if __name__ == "__main__":
    sys.exit(main())
