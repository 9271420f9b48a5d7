"""Importing UniPR-3D checkpoints: full-size layouts of both released variants, strictness, the converter CLI."""

import json
import math
import zlib
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import traverse_util
from safetensors.numpy import load_file, save_file

from unipr3d_jax import HeadConfig, load_backbone, load_unipr3d, preset
from unipr3d_jax.convert import main
from unipr3d_jax.weights.checkpoint_files import TensorSource, open_checkpoint
from unipr3d_jax.weights.torch_mapping import ConversionError, convert_source


def _full_layout(fixtures_dir, variant):
    entry = json.loads((fixtures_dir / "unipr3d_full_keys.json").read_text())[variant]
    return {key: tuple(shape) for key, shape, *_ in entry["keys"]}, entry["counts"]


SPOT_CHECKED = ("aggregator.global_blocks.23.attn.qkv.weight", "aggregator.global_blocks.23.attn.qkv.lora_B",
                "dino_salad_head.patch_score.3.weight", "aggregator.patch_embed.patch_embed.proj.weight")


def _random_source(shapes, prefix=""):
    """A checkpoint held in memory: each tensor drawn on request, from a seed derived from its key."""
    keys = {prefix + k: k for k in shapes}

    def get(_, key):  # random where the test looks, zeros elsewhere (drawing 1.2B numbers takes half a minute)
        if keys[key] not in SPOT_CHECKED:
            return np.zeros(shapes[keys[key]], np.float32)
        return np.random.default_rng(zlib.crc32(key.encode())).random(shapes[keys[key]], dtype=np.float32)

    return TensorSource(Path("random.ckpt"), "torch", {k: shapes[v] for k, v in keys.items()},
                        {k: "float32" for k in keys}, object(), get, {"hyper_parameters": {"lora_alpha": 16}})


@pytest.mark.slow
@pytest.mark.parametrize("variant, lora_rank", [("multi_frame_VGGTPR_LoRA", 8), ("single_frame_VGGTPR_Finetune", 0)])
def test_full_size_released_layouts(fixtures_dir, variant, lora_rank):
    shapes, counts = _full_layout(fixtures_dir, variant)
    source = _random_source(shapes, prefix="model.")  # as in the released Lightning checkpoints
    config, variables, report = convert_source(source, dino_num_heads=16)
    assert config.backbone == preset("vggt_1b", lora_rank=lora_rank, lora_alpha=16.0)
    assert config.heads == HeadConfig() and config.descriptor_dim == 17152
    assert report["mapped_tensors"] + report["dropped_tensors"] == len(shapes)
    assert report["dropped"]["masked-token training only; unused at inference"]["keys"] == [
        "aggregator.patch_embed.mask_token"]
    assert report["mapped_parameters"] == counts["total"] - 1024
    flat = traverse_util.flatten_dict(variables)
    lora_leaves = [p for p in flat if p[0] == "lora"]
    assert len(lora_leaves) == 2 * 192 * (lora_rank > 0)
    assert sum(flat[p].size for p in lora_leaves) == counts.get("lora_total", 0)
    # Spot checks of the layouts: a LoRA linear, a 1x1 conv of a head, the patch-embedding conv.
    get = source.get  # keys without the prefix once the converter has stripped it
    qkv = ("aggregator", "global_blocks_23", "attn", "qkv")
    np.testing.assert_array_equal(flat[("params", *qkv, "kernel")],
                                  get("aggregator.global_blocks.23.attn.qkv.weight").T)
    if lora_rank:
        np.testing.assert_array_equal(flat[("lora", *qkv, "lora_B")],
                                      get("aggregator.global_blocks.23.attn.qkv.lora_B").T)
    np.testing.assert_array_equal(flat[("params", "dino_salad_head", "patch_score", "3", "kernel")],
                                  get("dino_salad_head.patch_score.3.weight")[:, :, 0, 0].T)
    np.testing.assert_array_equal(flat[("params", "aggregator", "patch_embed", "patch_embed", "proj", "kernel")],
                                  get("aggregator.patch_embed.patch_embed.proj.weight").transpose(2, 3, 1, 0))


@pytest.fixture(scope="module")
def tiny_state(fixtures_dir):
    return load_file(fixtures_dir / "unipr3d_tiny.safetensors")


@pytest.mark.parametrize("change, key", [
    ("rename", "aggregator.frame_blocks.1.attn.qkv.lora_B"),
    ("remove", "geo_salad_head.register_token_pooling.gem.p"),
    ("reshape", "dino_salad_head.patch_score.3.bias"),
    ("reshape", "aggregator.global_blocks.0.mlp.fc2.lora_A"),
])
def test_tampered_state_dict_fails_naming_the_key(tmp_path, tiny_state, change, key):
    tensors = dict(tiny_state)
    if change == "rename":
        tensors[key + "_renamed"] = tensors.pop(key)
    elif change == "remove":
        del tensors[key]
    else:
        tensors[key] = np.zeros(tensors[key].shape[:-1] + (tensors[key].shape[-1] + 1,), np.float32)
    path = tmp_path / "tampered.safetensors"
    save_file(tensors, path)
    with pytest.raises(ConversionError) as error:
        load_unipr3d(path, dino_num_heads=4)
    assert f"'{key}'" in str(error.value)
    if change == "rename":
        assert f"'{key}_renamed'" in str(error.value)


def test_converted_directory_round_trip(tmp_path, fixtures_dir, capsys):
    src = fixtures_dir / "unipr3d_tiny.safetensors"
    assert main([str(src), str(tmp_path / "converted"), "--dino-num-heads", "4"]) == 0
    out = capsys.readouterr().out
    assert "lora_alpha=8: not stored" in out and "applied on top of the stored base weights" in out
    report = json.loads((tmp_path / "converted" / "provenance.json").read_text())["converted_from"]
    assert report["model"] == "unipr3d" and report["mapped_tensors"] == 186
    model_dir, variables_dir = load_unipr3d(tmp_path / "converted")
    model_file, variables_file = load_unipr3d(src, dino_num_heads=4)
    assert model_dir.config == model_file.config
    jax.tree.map(np.testing.assert_array_equal, variables_dir, variables_file)
    base_model, base_variables = load_unipr3d(tmp_path / "converted", stored_lora="ignore")
    assert "lora" not in base_variables and base_model.config.backbone.lora_rank == 0


def test_ignored_lora_is_reported_as_dropped(fixtures_dir):
    with open_checkpoint(fixtures_dir / "unipr3d_tiny.safetensors") as source:
        config, variables, report = convert_source(source, stored_lora="ignore", dino_num_heads=4)
    [ignored] = [v for reason, v in report["dropped"].items() if "stored_lora='ignore'" in reason]
    assert ignored["count"] == 32 and "lora" not in variables and config.backbone.lora_rank == 0
    assert report["mapped_parameters"] + ignored["parameters"] + 48 == sum(
        math.prod(s) for s in source.shapes.values())


def test_loaders_refuse_the_other_kind(fixtures_dir):
    with pytest.raises(ValueError, match="holds a UniPR-3D model; load it with load_unipr3d"):
        load_backbone(fixtures_dir / "unipr3d_tiny.safetensors", dino_num_heads=4)
    with pytest.raises(ValueError, match="holds a VGGT backbone; load it with load_backbone"):
        load_unipr3d(fixtures_dir / "vggt_tiny.safetensors")
