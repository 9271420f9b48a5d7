"""Fine-tunes UniPR-3D: `python train.py --config configs/seq5.py --config.data.root=/data/msls ...`.

The command lives in unipr3d_jax/train_command.py (also installed as `unipr3d-train`).
"""

from unipr3d_jax.train_command import console_main

if __name__ == "__main__":
    console_main()
