"""The whole UniPR-3D model against the PyTorch reference (tests/fixtures/unipr3d_tiny*), through load_unipr3d."""

import collections
import json

import jax
import numpy as np
import pytest
import torch
from flax import traverse_util
from safetensors.numpy import load_file

from unipr3d_jax import load_unipr3d, merge_lora
from unipr3d_jax.backbone import VGGTBackbone
from unipr3d_jax.heads import SaladHead

BOUND = 2e-5
CASES = ("multi", "single", "hr")


@pytest.fixture(scope="module")
def io(fixtures_dir):
    return load_file(fixtures_dir / "unipr3d_tiny_io.safetensors")


@pytest.fixture(scope="module")
def state(fixtures_dir):
    return load_file(fixtures_dir / "unipr3d_tiny.safetensors")


@pytest.fixture(scope="module")
def lightning_ckpt(tmp_path_factory, fixtures_dir, state):
    """A checkpoint laid out as Lightning 2.6 writes the reference's: "model."-prefixed keys in state_dict order,
    beside plain-data entries (unipr3d_tiny.json, "lightning_checkpoint")."""
    order = [k for k, *_ in json.loads((fixtures_dir / "unipr3d_tiny.json").read_text())["state_dict"]["keys"]]
    path = tmp_path_factory.mktemp("lightning") / "vggt_pose_(01)_R1[0.5000]_R5[0.7000].ckpt"
    torch.save({
        "epoch": 1, "global_step": 8, "pytorch-lightning_version": "2.6.0",
        "state_dict": collections.OrderedDict((f"model.{k}", torch.from_numpy(state[k].copy())) for k in order),
        "loops": {"fit_loop": {"state_dict": {}, "epoch_progress": {"total": {"ready": 2}}}},
        "hparams_name": "kwargs",
        "hyper_parameters": {"lora_rank": 4, "lora_alpha": 8, "lora_dropout": 0.0, "lr": 1e-5, "optimizer": "adamw",
                             "lr_sched_args": {"start_factor": 1, "end_factor": 0.2, "total_iters": 4000}},
    }, path)
    return path


@pytest.fixture(scope="module")
def loaded(fixtures_dir):
    return load_unipr3d(fixtures_dir / "unipr3d_tiny.safetensors", dino_num_heads=4)


def images(io, case):
    if case == "hr":
        x = io["input.images_hr_uint8"].astype(np.float32) / np.float32(255)
    else:
        x = io[f"input.images_{case}"]
    return x.transpose(0, 1, 3, 4, 2)  # (B, S, 3, H, W) -> (B, S, H, W, 3)


@pytest.fixture(scope="module")
def describe(loaded):
    model, _ = loaded
    return jax.jit(model.apply)


@pytest.mark.parametrize("case", CASES)
def test_descriptor(io, loaded, describe, case):
    _, variables = loaded
    ours = describe(variables, images(io, case))
    np.testing.assert_allclose(ours, io[f"{case}.descriptor"], atol=BOUND, rtol=0)


@pytest.mark.parametrize("case", CASES)
def test_descriptor_with_lora_merged(io, loaded, describe, case):
    model, variables = loaded
    ours = describe(merge_lora(model, variables), images(io, case))
    np.testing.assert_allclose(ours, io[f"merged.{case}.descriptor"], atol=BOUND, rtol=0)


def test_merged_weights_are_loralibs(io, loaded):
    model, variables = loaded
    merged = traverse_util.flatten_dict(merge_lora(model, variables)["params"])
    names = [k.removeprefix("merged_weight.") for k in io if k.startswith("merged_weight.")]
    assert len(names) == 16  # every LoRA linear of the 2 frame and 2 global blocks
    for name in names:
        block, index, *rest = name.removeprefix("aggregator.").split(".")
        kernel = merged[("aggregator", f"{block}_{index}", *rest[:-1], "kernel")]
        np.testing.assert_allclose(kernel.T, io[f"merged_weight.{name}"], atol=1e-6, rtol=0, err_msg=name)


def test_lightning_checkpoint_loads_the_same_variables(lightning_ckpt, loaded, capsys):
    model, variables = load_unipr3d(lightning_ckpt, dino_num_heads=4)
    assert "applied on top of the stored base weights" in capsys.readouterr().out
    assert model.config == loaded[0].config
    assert model.config.backbone.lora_alpha == 8.0  # read from hyper_parameters
    jax.tree.map(np.testing.assert_array_equal, variables, loaded[1])


def test_stored_base_alone(io, fixtures_dir, loaded, capsys):
    model, variables = load_unipr3d(fixtures_dir / "unipr3d_tiny.safetensors", stored_lora="ignore",
                                    dino_num_heads=4)
    assert "stored base weights alone" in capsys.readouterr().out
    assert "lora" not in variables and model.config.backbone.lora_rank == 0
    jax.tree.map(np.testing.assert_array_equal, variables["params"], loaded[1]["params"])
    base_only = jax.jit(model.apply)(variables, images(io, "multi"))
    assert np.abs(base_only - io["multi.descriptor"]).max() > 1e-2  # the fixture's LoRA branch is large


@pytest.mark.parametrize("case", ["multi", "single"])
def test_last_aggregator_layer(io, loaded, case):
    model, variables = loaded
    sub = {collection: tree["aggregator"] for collection, tree in variables.items()}
    out = jax.jit(VGGTBackbone(model.config.backbone).apply)(sub, images(io, case))
    np.testing.assert_allclose(out["layers"][-1], io[f"{case}.aggregated_tokens_last"], atol=BOUND, rtol=0)
    np.testing.assert_allclose(out["dino_patches"].reshape(io[f"{case}.dino_patch_tokens"].shape),
                               io[f"{case}.dino_patch_tokens"], atol=BOUND, rtol=0)


@pytest.mark.parametrize("case", ["multi", "single"])
@pytest.mark.parametrize("head", ["geo", "dino"])
def test_each_head_on_the_reference_tokens(io, loaded, case, head):
    model, variables = loaded
    batch, frames = io[f"{case}.descriptor"].shape[0], images(io, case).shape[1]
    if head == "geo":
        tokens = io[f"{case}.aggregated_tokens_last"]
    else:
        parts = [io[f"{case}.dino_cls_token"][:, None], io[f"{case}.dino_reg_tokens"], io[f"{case}.dino_patch_tokens"]]
        tokens = np.concatenate(parts, axis=1).reshape(batch, frames, -1, parts[0].shape[-1])
    module = SaladHead(model.config.heads, patch_start_idx=5, use_first_token=head == "dino")
    ours = jax.jit(module.apply)({"params": variables["params"][f"{head}_salad_head"]}, tokens)
    np.testing.assert_allclose(ours, io[f"{case}.{head}_descriptor"], atol=BOUND, rtol=0)


def _cosine(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))


@pytest.mark.slow
def test_bfloat16_descriptors_on_fixture_inputs_and_street_images(io, fixtures_dir):
    """bfloat16 compute (float32 parameters), the default on accelerators, against float32: cosine >= 0.999."""
    from unipr3d_jax.data.synthetic import CONDITIONS, Street, render

    model, variables = load_unipr3d(fixtures_dir / "unipr3d_tiny.safetensors", dino_num_heads=4,
                                    compute_dtype="bfloat16")
    assert model.config.backbone.compute_dtype == "bfloat16"
    low = jax.jit(model.apply)
    street = Street.random(200.0, 2)
    streets = np.stack([[render(street, x + 3 * i, CONDITIONS[c], (70, 98)) for i in range(3)]
                        for x, c in ((20.0, "day"), (90.0, "night"))]).astype(np.float32) / 255.0
    reference, _ = load_unipr3d(fixtures_dir / "unipr3d_tiny.safetensors", dino_num_heads=4, compute_dtype="float32")
    for name, x in (("multi", images(io, "multi")), ("streets", streets)):
        ours, exact = low(variables, x), jax.jit(reference.apply)(variables, x)
        assert _cosine(ours, exact).min() >= 0.999, name
        assert np.abs(np.asarray(ours) - np.asarray(exact)).max() > 1e-5, name  # it did compute in bfloat16


def test_scanned_layout_keeps_parity(io, fixtures_dir):
    model, variables = load_unipr3d(fixtures_dir / "unipr3d_tiny.safetensors", dino_num_heads=4, scan_layers=True)
    assert "layer_pairs" in variables["params"]["aggregator"] and "layer_pairs" in variables["lora"]["aggregator"]
    ours = jax.jit(model.apply)(variables, images(io, "multi"))
    np.testing.assert_allclose(ours, io["multi.descriptor"], atol=BOUND, rtol=0)
    merged = jax.jit(model.apply)(merge_lora(model, variables), images(io, "multi"))
    np.testing.assert_allclose(merged, io["merged.multi.descriptor"], atol=BOUND, rtol=0)
