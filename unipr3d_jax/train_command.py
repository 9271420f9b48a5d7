"""Fine-tunes UniPR-3D: `python train.py --config configs/seq5.py --config.data.root=/data/msls ...` (or
`unipr3d-train`, the same command installed as a console script).

A variant goes after a colon (`configs/seq5.py:two_stage`, several comma-separated); any setting can be
overridden with `--config.<key>=<value>`. The recipes of configs/ ship in the package and can be named instead of a
path: `unipr3d-train --config seq5:bf16`. Running the same command again resumes from the workdir's latest
checkpoint. SIGTERM saves a checkpoint at the next step and exits with status 143.
"""

from __future__ import annotations

import sys

from absl import app
from ml_collections import config_flags

from unipr3d_jax.cli import exit_at_once, run_config_command
from unipr3d_jax.data.pipelines import InputStalled
from unipr3d_jax.training.loop import INTERRUPTED, TrainingDiverged, train

_CONFIG = config_flags.DEFINE_config_file("config", None,
                                          "training settings: a file (configs/seq5.py) or a packaged recipe (seq5)")


def main(argv) -> int:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if _CONFIG.value is None:
        raise app.UsageError("--config is required, e.g. --config configs/seq5.py or --config seq5")
    try:
        result = train(_CONFIG.value)
    except InputStalled as error:  # a stuck reader thread would keep the process from exiting
        exit_at_once(str(error))
    except (ValueError, OSError, TrainingDiverged) as error:  # settings (ConfigError), data, weights, a full disk
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{result['status']} at step {result['step']} ({result['skipped']} non-finite micro-batches skipped)")
    return 143 if result["status"] == INTERRUPTED else 0


def console_main() -> None:
    run_config_command(main, __doc__)
