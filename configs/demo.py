"""The demo run behind `make demo`: the seq5 recipe on a generated MSLS-format street world, with a small UniPR-3D.

    python -m unipr3d_jax.demo                      # generates the world, evaluates, trains, evaluates again
    python train.py --config configs/demo.py        # the training part alone (after the world exists)

The model keeps every part of the real one (DINOv2-style encoder, alternating frame and global blocks, camera and
register tokens, both heads, Sinkhorn) at reduced sizes and small images, and starts from random weights since no
weights can be downloaded on a fresh machine. Starting from random weights, there is nothing for LoRA to adapt:
the whole aggregator trains with the heads. Hard negatives come from a cached pool refreshed every epoch, as in
the cached_mining variant of seq5. It is seq5's `tiny,cached_mining` with the changes below; the same config
runs unchanged on a GPU.
"""

from pathlib import Path

from unipr3d_jax.config_files import load_config_file
from unipr3d_jax.data.msls import TRAIN_CITIES

WORLD = "runs/demo/world"  # holds msls/: the generated train_val cities


def get_config():
    c = load_config_file(Path(__file__).with_name("seq5.py").as_posix() + ":tiny,cached_mining")
    c.workdir = "runs/demo/train"
    c.data.root = f"{WORLD}/msls"
    c.data.cities = TRAIN_CITIES[:12]  # many short streets: the model must learn places, not memorise four
    c.data.sequence_length = 5
    c.data.num_positives, c.data.num_negatives = 1, 5
    c.model.backbone.lora_rank = 0
    c.model.heads.dropout = 0.1
    c.batch_size = 4
    c.optimizer.learning_rate, c.optimizer.weight_decay = 1e-3, 1e-4
    c.optimizer.schedule = "warmup_cosine"
    c.stages = [dict(name="all", epochs=8, trainable=("heads", "aggregator"))]
    c.mining.pool_size, c.mining.batch_size = 200, 16
    c.checkpoint.every_steps = 100
    c.log_every_steps = 10
    c.validation.dataset = ""  # the demo evaluates before and after training itself
    return c
