"""The released single-frame recipe: GSV-Cities, 15 places x 4 images, multi-similarity loss and miner.

    python train.py --config configs/single_gsv.py --config.data.root=/data/gsv_cities \
        --config.init.backbone=converted/vggt_1b --config.workdir=runs/single_gsv

It fine-tunes the last DINOv2 block, the last frame block and both heads (no LoRA), with AdamW at 6e-5 for 4
epochs. Variants: paper (0.5-epoch linear warm-up, then cosine decay, as the paper describes), bf16, tiny.
"""

from unipr3d_jax.training.settings import apply_variants, base_config, tiny_model


def _paper(c):
    c.optimizer.schedule = "warmup_cosine"
    c.optimizer.warmup_epochs = 0.5


def _bf16(c):
    c.model.backbone.compute_dtype = "bfloat16"


def _tiny(c):
    tiny_model(c)
    c.stages = [dict(name="last_blocks", epochs=4, trainable=(
        "heads", "aggregator/patch_embed/blocks_1", "aggregator/frame_blocks_1"))]
    c.batch_size = 4
    c.optimizer.learning_rate = 1e-3


VARIANTS = {"paper": _paper, "bf16": _bf16, "tiny": _tiny}


def get_config(variant: str = ""):
    c = base_config()
    c.workdir = "runs/single_gsv"
    c.data.kind = "gsv_cities"
    c.data.sequence_length = 1
    c.data.images_per_place = 4
    c.batch_size = 15
    c.grad_accumulation = 1
    c.loss.name = "multi_similarity"
    c.loss.epsilon, c.loss.alpha, c.loss.beta, c.loss.base = 0.1, 1.0, 50.0, 0.0
    c.model.backbone.lora_rank = 0
    c.optimizer.learning_rate, c.optimizer.weight_decay = 6e-5, 9.5e-9
    c.optimizer.schedule, c.optimizer.end_factor, c.optimizer.decay_steps = "linear", 0.2, 4000
    c.stages = [dict(name="last_blocks", epochs=4, trainable=(
        "heads", "aggregator/patch_embed/blocks_23", "aggregator/frame_blocks_23"))]
    c.validation.dataset = "msls_val"
    c.validation.sequence_length = 1
    return apply_variants(c, variant, VARIANTS)
