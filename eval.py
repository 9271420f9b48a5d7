"""Recall@k of a UniPR-3D model: `python eval.py --config configs/eval.py:msls_val --config.checkpoint=...`.

The command lives in unipr3d_jax/eval_command.py (also installed as `unipr3d-eval`).
"""

from unipr3d_jax.eval_command import console_main

if __name__ == "__main__":
    console_main()
