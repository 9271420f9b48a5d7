"""ONNX and StableHLO exports give the JAX model's descriptors (the tiny fixture model; a full-width one at depth 1)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest

from jax_processes import jax_process_env
from unipr3d_jax.config import UniPR3DConfig, preset
from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.export import TOLERANCE, main
from unipr3d_jax.model import init_unipr3d
from unipr3d_jax.weights.model_dir import write_model_dir


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory, fixtures_dir):
    out = tmp_path_factory.mktemp("export") / "model"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(out), "--dino-num-heads", "4"]) == 0
    return out


def _report(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.mark.slow
def test_onnx_export_matches_jax(tiny_model, tmp_path, capsys):
    assert main([str(tiny_model), str(tmp_path / "tiny.onnx"), "--format", "onnx", "--frames", "2",
                 "--image-size", "56x70"]) == 0
    report = _report(capsys)
    assert report["input_shape"] == [1, 2, 56, 70, 3] and report["descriptor_dim"] == 352
    assert report["max_abs_difference"] <= TOLERANCE


@pytest.mark.slow
def test_stablehlo_export_runs_without_the_model_code(tiny_model, tmp_path, capsys):
    out = tmp_path / "hlo"
    assert main([str(tiny_model), str(out), "--format", "stablehlo", "--frames", "3", "--image-size", "42x56",
                 "--batch-size", "2"]) == 0
    assert _report(capsys)["max_abs_difference"] <= TOLERANCE
    from unipr3d_jax import load_unipr3d

    model, variables = load_unipr3d(tiny_model, compute_dtype="float32")
    images = np.random.default_rng(5).uniform(size=(2, 3, 42, 56, 3)).astype(np.float32)
    np.save(tmp_path / "images.npy", images)
    with jax.default_matmul_precision("highest"):
        expected = np.asarray(jax.jit(model.apply)(variables, images))
    script = textwrap.dedent(f"""
        import sys, jax, numpy as np, safetensors.numpy
        exported = jax.export.deserialize(bytearray(open({str(out / "program.bin")!r}, "rb").read()))
        weights = safetensors.numpy.load_file({str(out / "weights.safetensors")!r})
        descriptors = exported.call([weights[k] for k in sorted(weights)], np.load({str(tmp_path / "images.npy")!r}))
        assert not any(name.startswith("unipr3d_jax") for name in sys.modules)
        np.save({str(tmp_path / "out.npy")!r}, np.asarray(descriptors))
    """)
    finished = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                              cwd=tmp_path, env=dict(os.environ, PYTHONPATH=""))
    assert finished.returncode == 0, finished.stderr[-3000:]
    np.testing.assert_allclose(np.load(tmp_path / "out.npy"), expected, atol=TOLERANCE, rtol=0)


@pytest.mark.slow
def test_a_stablehlo_export_into_a_bucket_is_the_local_one(tiny_model, tmp_path, gcs, capsys):
    from unipr3d_jax.export import run_stablehlo
    from unipr3d_jax.locations import location

    bucket = location(gcs.make_bucket("exports"))
    for out in (str(bucket / "hlo"), str(tmp_path / "hlo")):
        assert main([str(tiny_model), out, "--format", "stablehlo", "--image-size", "42x56"]) == 0
        assert _report(capsys)["max_abs_difference"] <= TOLERANCE
    assert sorted(p.name for p in (bucket / "hlo").iterdir()) == ["program.bin", "weights.safetensors"]
    for name in ("program.bin", "weights.safetensors"):
        assert (bucket / "hlo" / name).read_bytes() == (tmp_path / "hlo" / name).read_bytes()
    images = np.random.default_rng(1).uniform(size=(1, 1, 42, 56, 3)).astype(np.float32)
    np.testing.assert_array_equal(run_stablehlo(bucket / "hlo", images), run_stablehlo(tmp_path / "hlo", images))
    assert main([str(tiny_model), str(bucket / "hlo"), "--format", "stablehlo", "--image-size", "42x56"]) == 1
    assert f"{bucket / 'hlo'}: already exists" in capsys.readouterr().err


@pytest.mark.slow
def test_onnx_export_of_a_full_width_model_at_depth_one(tmp_path, capsys):
    config = UniPR3DConfig(preset("vggt_1b", depth=1, dino_depth=1))  # 1024 wide, 16 heads, the released heads
    model, variables = init_unipr3d(config, jax.random.key(0))
    write_model_dir(tmp_path / "model", config, variables, {"test": "random weights"})
    assert main([str(tmp_path / "model"), str(tmp_path / "wide.onnx"), "--format", "onnx", "--image-size",
                 "126x140"]) == 0
    report = _report(capsys)
    assert report["descriptor_dim"] == 17152 and report["max_abs_difference"] <= TOLERANCE


def test_export_needs_a_known_format(tiny_model, capsys):
    with pytest.raises(SystemExit):
        main([str(tiny_model), "x", "--format", "tflite"])


def test_an_existing_output_is_kept_unless_overwrite_and_the_checkpoint_never(tiny_model, tmp_path, capsys):
    out = tmp_path / "model.onnx"
    out.write_bytes(b"someone's file")
    assert main([str(tiny_model), str(out), "--format", "onnx"]) == 1
    assert f"{out}: already exists; choose a new output or pass --overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"someone's file"
    for target in (tiny_model, tiny_model / "variables"):  # the checkpoint, or a folder inside it
        assert main([str(tiny_model), str(target), "--format", "stablehlo", "--overwrite"]) == 1
        assert "is, or holds, the checkpoint being exported" in capsys.readouterr().err
    assert (tiny_model / "config.json").is_file()


@pytest.mark.slow
def test_a_failed_export_leaves_nothing_and_an_overwrite_replaces_whole(tiny_model, tmp_path, capsys, monkeypatch):
    from unipr3d_jax import export as export_module

    out = tmp_path / "hlo"
    out.mkdir()
    (out / "old.txt").write_text("an earlier export")

    def disk_full(model, variables, staged, shape):
        staged.mkdir()
        (staged / "program.bin").write_bytes(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(export_module, "export_stablehlo", disk_full)
    assert main([str(tiny_model), str(out), "--format", "stablehlo", "--image-size", "28x28", "--overwrite"]) == 1
    assert "No space left on device" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hlo"] and (out / "old.txt").is_file()
    monkeypatch.undo()
    killed = subprocess.Popen([sys.executable, "-m", "unipr3d_jax.export", str(tiny_model), str(out), "--format",
                               "stablehlo", "--image-size", "42x56", "--overwrite"], env=jax_process_env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    staging = tmp_path / f".hlo.partial-{killed.pid}"
    while not staging.exists() and killed.poll() is None:
        time.sleep(0.005)
    killed.kill()
    assert killed.wait() == -signal.SIGKILL and staging.is_dir(), "the export finished before it could be killed"
    running = tmp_path / f".hlo.partial-{os.getppid()}"  # a running export's: kept
    running.mkdir()
    assert main([str(tiny_model), str(out), "--format", "stablehlo", "--image-size", "42x56", "--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["program.bin", "weights.safetensors"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [running.name, "hlo"]  # the killed export's folder is gone
