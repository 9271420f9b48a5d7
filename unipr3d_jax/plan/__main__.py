"""Check a run before you rent a machine: `python -m unipr3d_jax.plan --config configs/seq5.py --target v5e:2x4`
(or `unipr3d-plan`, the same command installed as a console script).

Builds the program the run would build (a training recipe's train step, or eval's forward pass) through the same
functions train.py and eval.py use, with abstract weights and inputs, compiles it with XLA's own compiler for the
target's chips on this machine (no accelerator needed) and prints per device the memory it needs against what the
device has, whether it fits, the FLOPs, on TPU the compiler's estimate of the step time and the MFU it implies, and on
every platform a roofline estimate of every instruction with the fused kernels costed (`--breakdown` splits it).
`--find-batch` searches for the largest batch that fits by compiling, `--find-remat` a train step's rematerialisation
policy with the least recomputation that fits; `--json` writes the verdicts. Settings are
overridden as on the run's command line (`--config.model.backbone.attention_implementation=splash`).

Targets: TPU slices by libtpu's names (v5e:2x4, v5p:2x2x1, v6e:2x2) and GPUs by name and count (h100:8, h200:1,
a100-80:1, rtx4090:1); the compilers come with the extras plan-tpu and plan-gpu.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
from absl import app, flags
from ml_collections import config_flags

from unipr3d_jax.cli import run_config_command
from unipr3d_jax.plan.report import check_json_destination, plan, write_json

_CONFIG = config_flags.DEFINE_config_file("config", None, "a training recipe (configs/seq5.py, seq5:bf16) or eval's "
                                          "config (configs/eval.py, eval)")
_TARGET = flags.DEFINE_multi_string("target", None, "v5e:2x4, v5p:2x2x1, h100:8, h200:1, a100-80:1, rtx4090:1 "
                                    "(repeatable)")
_BATCH = flags.DEFINE_integer("batch-size", None, "global batch to compile (default: the config's)", lower_bound=1)
_FIND = flags.DEFINE_boolean("find-batch", False, "also search for the largest batch that fits, by compiling")
_REMAT = flags.DEFINE_boolean("find-remat", False, "for a train step: also compile it with each rematerialisation "
                              "policy, the least recomputation first, to the first that fits")
_JSON = flags.DEFINE_string("json", "", "write the verdicts here (JSON)")
_BREAKDOWN = flags.DEFINE_boolean("breakdown", False, "also print the roofline estimate by category and its ten "
                                  "costliest instructions (always in the JSON)")


def main(argv) -> int:
    # The compile-only devices live beside the CPU backend; on a machine without a GPU an installed CUDA plugin
    # would otherwise stop JAX at start-up (its libraries check).
    jax.config.update("jax_platforms", "cpu")
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    if _CONFIG.value is None or not _TARGET.value:
        raise app.UsageError("--config and --target are required, e.g. --config seq5 --target a100-80:1")
    config_name = Path(flags.FLAGS["config"].config_filename).stem
    try:
        if _JSON.value:
            check_json_destination(_JSON.value)
        result = plan(_CONFIG.value, config_name, _TARGET.value, _BATCH.value, _FIND.value, _BREAKDOWN.value,
                      _REMAT.value)
    except (ValueError, RuntimeError) as error:  # a target, a setting, a program the compiler refuses
        print(f"error: {error}", file=sys.stderr)
        return 2
    if _JSON.value:
        write_json(_JSON.value, result)
    return 0


def console_main() -> None:
    run_config_command(main, __doc__)


if __name__ == "__main__":
    console_main()
