"""The released multi-frame recipe: MSLS sequences of 5 frames at 392x518, semi-hard triplet loss, LoRA.

    python train.py --config configs/seq5.py --config.data.root=/data/msls \
        --config.init.backbone=converted/vggt_1b --config.workdir=runs/seq5

Variants (after a colon, comma-separated): two_stage (heads first, then heads + LoRA), cached_mining (hard
negatives from a cached pool instead of random ones), bf16 (bfloat16 compute, float32 parameters), remat
(recompute each aggregator block in the backward pass), scan (the 24 layer pairs as one scanned
block: one compiled pair instead of 24), tiny (a small model on small images, for CPU checks).

The reference's LoRA adapters stop learning after the first epoch: Lightning restores train mode after each
validation without calling loralib's train(), so the merged update is never un-merged and lora_A/lora_B get no
gradient from epoch 2 on. This trainer keeps training them for all 8 epochs, as the recipe intends.
"""

from unipr3d_jax.training.settings import apply_variants, base_config, tiny_model


def _two_stage(c):
    c.stages = [dict(name="heads", epochs=1, trainable=("heads",)),
                dict(name="heads_lora", epochs=7, trainable=("heads", "lora"))]


def _cached_mining(c):
    c.mining.cached = True


def _bf16(c):
    c.model.backbone.compute_dtype = "bfloat16"


def _scan(c):
    c.model.backbone.scan_layers = True


def _remat(c):
    c.model.backbone.remat = "full"


def _tiny(c):
    tiny_model(c)
    c.data.sequence_length = 3
    c.data.num_negatives = 3
    c.data.queries_per_epoch = 0  # all
    c.batch_size = 2
    c.grad_accumulation = 1
    c.optimizer.learning_rate = 1e-3
    c.validation.sequence_length = 3


VARIANTS = {"two_stage": _two_stage, "cached_mining": _cached_mining, "bf16": _bf16, "remat": _remat, "scan": _scan,
            "tiny": _tiny}


def get_config(variant: str = ""):
    c = base_config()
    c.workdir = "runs/seq5"
    c.data.kind = "msls"
    c.data.sequence_length = 5
    c.data.num_positives, c.data.num_negatives = 2, 8
    c.data.queries_per_epoch = 4000
    c.batch_size = 3
    c.grad_accumulation = 4
    c.loss.name = "semi_hard_triplet"
    c.loss.margin = 0.1
    c.optimizer.learning_rate, c.optimizer.weight_decay = 1e-5, 9.5e-9
    c.optimizer.schedule, c.optimizer.end_factor, c.optimizer.decay_steps = "linear", 0.2, 4000
    c.stages = [dict(name="heads_lora", epochs=8, trainable=("heads", "lora"))]
    c.validation.dataset = "msls_val_seq"
    c.validation.sequence_length = 5
    return apply_variants(c, variant, VARIANTS)
