"""The converter: both source formats, strictness in both directions, untrusted pickles, the full VGGT-1B layout."""

import json
import math

import jax
import numpy as np
import pytest
import torch
from flax import traverse_util
from safetensors.numpy import load_file, save_file

from unipr3d_jax import load_backbone, preset
from unipr3d_jax.convert import main
from unipr3d_jax.weights.checkpoint_files import CheckpointError, open_checkpoint
from unipr3d_jax.weights.torch_mapping import ConversionError, convert_source, infer_config, plan_conversion


@pytest.fixture(scope="module")
def tiny_tensors(fixtures_dir):
    return load_file(fixtures_dir / "vggt_tiny.safetensors")


@pytest.fixture(scope="module")
def converted(tmp_path_factory, fixtures_dir, tiny_tensors):
    """The fixture converted through the CLI from .safetensors and from a .pt holding the same tensors."""
    root = tmp_path_factory.mktemp("converted")
    pt_path = root / "vggt_tiny.pt"
    torch.save({"model": {k: torch.from_numpy(v.copy()) for k, v in tiny_tensors.items()}}, pt_path)
    assert main([str(fixtures_dir / "vggt_tiny.safetensors"), str(root / "from_safetensors")]) == 0
    assert main([str(pt_path), str(root / "from_pt")]) == 0
    return root


def _flat_params(directory):
    _, variables = load_backbone(directory)
    return traverse_util.flatten_dict(jax.device_get(variables["params"]))


def test_safetensors_and_pt_give_the_same_checkpoint(converted, tiny_tensors):
    from_st, from_pt = _flat_params(converted / "from_safetensors"), _flat_params(converted / "from_pt")
    assert from_st.keys() == from_pt.keys()
    for path in from_st:
        np.testing.assert_array_equal(from_st[path], from_pt[path], err_msg="/".join(path))
    # Spot-check the layout transforms against the source tensors.
    np.testing.assert_array_equal(from_st[("frame_blocks_1", "attn", "qkv", "kernel")],
                                  tiny_tensors["aggregator.frame_blocks.1.attn.qkv.weight"].T)
    np.testing.assert_array_equal(from_st[("patch_embed", "patch_embed", "proj", "kernel")],
                                  tiny_tensors["aggregator.patch_embed.patch_embed.proj.weight"].transpose(2, 3, 1, 0))
    assert len(from_st) == len(tiny_tensors) - 1  # all but the unused mask_token


def test_converted_directory_matches_in_memory_conversion(converted, fixtures_dir):
    model_dir, variables_dir = load_backbone(converted / "from_safetensors")
    model_file, variables_file = load_backbone(fixtures_dir / "vggt_tiny.safetensors")
    assert model_dir.config == model_file.config
    images = np.random.default_rng(0).uniform(size=(1, 2, 28, 42, 3)).astype(np.float32)
    forward = jax.jit(model_dir.apply)  # one program for both: the same configs
    np.testing.assert_array_equal(forward(variables_dir, images)["layers"], forward(variables_file, images)["layers"])


def test_report_and_config(converted, tiny_tensors):
    report = json.loads((converted / "from_safetensors" / "provenance.json").read_text())["converted_from"]
    assert report["mapped_tensors"] == len(tiny_tensors) - 1
    assert report["dropped_tensors"] == 1
    [(reason, dropped)] = report["dropped"].items()
    assert dropped["keys"] == ["aggregator.patch_embed.mask_token"], reason
    assert report["mapped_parameters"] + 64 == 427456
    config = json.loads((converted / "from_safetensors" / "config.json").read_text())
    assert config["model"] == "vggt" and report["model"] == "vggt"
    assert (config["embed_dim"], config["depth"], config["num_heads"], config["dino_depth"]) == (64, 2, 4, 2)


def _write_variant(tmp_path, tensors, name):
    path = tmp_path / f"{name}.safetensors"
    save_file(tensors, path)
    return path


@pytest.mark.parametrize("change, named", [
    ("rename", "aggregator.frame_blocks.1.mlp.fc2.biass"),
    ("remove", "aggregator.global_blocks.0.attn.k_norm.bias"),
    ("add", "aggregator.global_blocks.0.attn.extra"),
    ("reshape", "aggregator.frame_blocks.0.mlp.fc2.bias"),
])
def test_tampered_checkpoint_fails_naming_the_tensor(tmp_path, tiny_tensors, change, named):
    tensors = dict(tiny_tensors)
    if change == "rename":
        tensors[named] = tensors.pop("aggregator.frame_blocks.1.mlp.fc2.bias")
    elif change == "remove":
        del tensors[named]
    elif change == "add":
        tensors[named] = np.zeros(3, np.float32)
    else:
        tensors[named] = np.zeros(65, np.float32)
    path = _write_variant(tmp_path, tensors, change)
    with pytest.raises(ConversionError) as error:
        convert_source(open_checkpoint(path))
    assert named in str(error.value)
    if change == "rename":  # both sides of the mismatch are reported
        assert "aggregator.frame_blocks.1.mlp.fc2.bias'" in str(error.value)
    if change == "reshape":
        assert "(65,)" in str(error.value) and "(64,)" in str(error.value)
    assert main([str(path), str(tmp_path / "out")]) == 1
    assert not (tmp_path / "out").exists()


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_malicious_pickle_is_refused(tmp_path, capsys):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"aggregator.camera_token": torch.zeros(1), "payload": _RunsCode(str(marker))}, path)
    with pytest.raises(CheckpointError, match="safetensors"):
        open_checkpoint(path)
    assert main([str(path), str(tmp_path / "out")]) == 1
    assert "refused" in capsys.readouterr().err
    assert not marker.exists()


def test_existing_output_is_not_overwritten(converted, fixtures_dir, capsys):
    target = converted / "from_safetensors"
    before = sorted(p.name for p in target.iterdir())
    assert main([str(fixtures_dir / "vggt_tiny.safetensors"), str(target)]) == 1
    assert "already exists" in capsys.readouterr().err
    assert sorted(p.name for p in target.iterdir()) == before


def test_head_count_override_is_checked(fixtures_dir):
    source = open_checkpoint(fixtures_dir / "vggt_tiny.safetensors")
    with pytest.raises(ConversionError, match="num_heads=8 contradicts"):
        infer_config(source.shapes, num_heads=8)
    config, notes = infer_config(source.shapes, dino_num_heads=2)
    assert config.dino_num_heads == 2 and not any("dino_num_heads" in n for n in notes)


def test_directory_rejects_size_overrides(converted):
    with pytest.raises(ValueError, match="fixed by the stored weights"):
        load_backbone(converted / "from_safetensors", depth=3)


def test_full_vggt_1b_layout(fixtures_dir):
    """All 1,797 keys of the real checkpoint: sizes inferred, the aggregator mapped, the four heads dropped."""
    keys = json.loads((fixtures_dir / "vggt_full_keys.json").read_text())["keys"]
    shapes = {k["key"]: tuple(k["shape"]) for k in keys}
    assert len(shapes) == 1797
    config, _ = infer_config(shapes, dino_num_heads=16)
    assert config == preset("vggt_1b")
    plan, dropped = plan_conversion(shapes, config)
    assert len(plan) + len(dropped) == 1797
    mapped_parameters = sum(math.prod(shapes[k]) for k in plan.values())
    assert mapped_parameters == 909_112_320 - 1024  # the aggregator without mask_token
    assert {k.split(".")[0] for k in dropped} == {"camera_head", "depth_head", "point_head", "track_head",
                                                   "aggregator"}
    assert [k for k in dropped if k.startswith("aggregator.")] == ["aggregator.patch_embed.mask_token"]
