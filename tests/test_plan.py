"""The planner (python -m unipr3d_jax.plan) with XLA's real TPU and GPU compilers on this CPU: the recipes' train
step and eval's forward pass built as the runs build them, compiled for compile-only TPU v5e and H100 devices, with
the fused attention kernels in the compiled programs, parameters laid out as the recipe says, memory that grows with
the batch, a program too big for the chip as a verdict; the largest-batch search; cuDNN attention's padding against
XLA's attention. The compilers come with the extras plan-tpu and plan-gpu; a test whose compiler is missing is
skipped naming its extra."""

import dataclasses
import json
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec

from unipr3d_jax import attention
from unipr3d_jax.config import tiny_unipr3d
from unipr3d_jax.config_files import load_config_file
from unipr3d_jax.plan import compiled as compiled_module
from unipr3d_jax.plan import report
from unipr3d_jax.plan.compiled import Verdict, compile_for, find_batch
from unipr3d_jax.plan.programs import build
from unipr3d_jax.plan.targets import GPU_EXTRA, TPU_EXTRA, TargetError, compiler_installed, resolve
from unipr3d_jax.weights.model_dir import CONFIG_FILE, config_to_json

needs_tpu = pytest.mark.skipif(not compiler_installed("tpu"),
                               reason=f"XLA's TPU compiler is not installed: pip install 'unipr3d-jax[{TPU_EXTRA}]'")
needs_gpu = pytest.mark.skipif(not compiler_installed("gpu"),
                               reason=f"XLA's GPU compiler is not installed: pip install 'unipr3d-jax[{GPU_EXTRA}]'")


def _recipe(spec: str, **changes):
    config = load_config_file(spec)
    for key, value in changes.items():
        section = config
        *parents, last = key.split(".")
        for parent in parents:
            section = section[parent]
        section[last] = value
    return config


def _tiny_eval(tmp_path, **changes):
    """eval's config for the tiny model on the tiny recipes' images (the planner reads only a model directory's
    config.json). At eval's 392x518 a forward pass took 19 s to compile for a v5e here, at 56x70 6 s."""
    (tmp_path / CONFIG_FILE).write_text(config_to_json(tiny_unipr3d()) + "\n")
    return _recipe("configs/eval.py", **{"checkpoint": str(tmp_path), "sequence_length": 3, "image_size": (56, 70),
                                         **changes})


def _state_bytes_per_device(program) -> int:
    """The train state's bytes on one device, from the shardings the program was given."""
    state = program.args[0]
    return sum(math.prod(x.sharding.shard_shape(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(state))


@pytest.mark.slow
@needs_tpu
def test_tiny_seq5_train_step_on_tpu_v5e_with_splash_replicated_or_split(tmp_path):
    """One compile, of the layout with a model axis; the replicated one is checked as built (mesh.model=1)."""
    target = resolve("v5e:2x2")
    assert target.count == 4 and target.platform == "tpu" and target.memory_bytes == 16 * 2 ** 30
    one_pair = {"model.backbone.depth": 1, "model.backbone.dino_depth": 1}  # less to compile
    splash = {"model.backbone.attention_implementation": "splash", **one_pair}
    replicated = build(_recipe("configs/seq5.py:tiny,bf16", **splash), target.devices, 4)
    assert all("model" not in x.sharding.spec for x in jax.tree.leaves(replicated.args[0]))
    with pytest.raises(compiled_module.ProgramDoesNotCompile, match="jax_default_matmul_precision='highest'"):
        compile_for(target, replicated)  # the tests' precision

    split = build(_recipe("configs/seq5.py:tiny,bf16", **{"mesh.model": 2, **splash}), target.devices, 4)
    with jax.default_matmul_precision(None):  # the runs' own
        verdict = compile_for(target, split)
    assert verdict.fits and not verdict.message
    assert set(verdict.fused_calls) == {"splash_mha_fwd_segmented_residuals", "splash_mha_dq_segmented_no_residuals",
                                        "splash_mha_dkv_segmented_no_residuals", "splash_mha_fwd_segmented_no_residuals"}
    assert verdict.flops > 0 and verdict.estimated_seconds > 0
    state_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(split.args[0]))
    assert _state_bytes_per_device(split) < 0.6 * state_bytes  # the 2-D weights are halved over the model axis
    assert _state_bytes_per_device(replicated) == state_bytes
    qkv = split.args[0].variables["params"]["aggregator"]["frame_blocks_0"]["attn"]["qkv"]["kernel"]
    assert qkv.shape == (64, 192) and qkv.sharding.spec == PartitionSpec(None, "model")  # its larger dimension
    assert split.args[1]["images"].sharding.spec == PartitionSpec("data")


@pytest.mark.slow
@needs_tpu
def test_eval_forward_on_tpu_falls_back_to_xla_under_highest_with_a_warning_and_too_big_is_a_verdict(
        tmp_path, monkeypatch, caplog):
    """Unset attention under the tests' 'highest' precision: splash refuses bfloat16 there, so XLA's attention runs,
    saying so once; libtpu's estimate gives an MFU bound."""
    monkeypatch.setattr(attention, "_warned", set())
    target = resolve("v5e:1x1")
    config = _tiny_eval(tmp_path)
    small = report.counted(config, target, compile_for(target, build(config, target.devices, 1)))
    assert small.fits and small.compute_dtype == "bfloat16"  # eval's default off CPU
    assert small.model_flops == small.flops  # a forward pass recomputes nothing
    assert small.fused_calls == () and small.attention == "default"
    assert [record.getMessage().split(",")[0] for record in caplog.records] == [
        "attention on tpu: XLA's attention instead of splash"] and "'highest'" in caplog.text
    assert 0 < report.mfu(small, target) < 1
    # 392x518 frames: XLA's attention holds a (5,205 x 5,205) score matrix per head and sequence
    huge = compile_for(target, build(_tiny_eval(tmp_path, image_size=(392, 518), attention_implementation="xla"),
                                     target.devices, 256))
    assert not huge.fits and "RESOURCE_EXHAUSTED" in huge.message and huge.total_bytes is None


@pytest.mark.slow
@needs_gpu
def test_tiny_train_step_and_eval_forward_on_two_h100s_with_cudnn(tmp_path):
    target = resolve("h100:2")
    assert target.count == 2 and target.platform == "gpu"
    assert target.usable_bytes == int(0.75 * target.memory_bytes)  # JAX's default memory fraction
    program = build(_recipe("configs/single_gsv.py:tiny", **{"model.backbone.attention_implementation": "xla"}),
                    target.devices, 2)
    train = compile_for(target, program)
    assert train.fits and train.program == "train_step" and train.attention == "xla" and train.fused_calls == ()
    state, batch = program.args  # replicated state, half the batch on each device
    state_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))
    assert train.argument_bytes == state_bytes + sum(x.size * x.dtype.itemsize for x in batch.values()) // 2
    assert train.alias_bytes == state_bytes  # the donated state
    # eval's frames: at 56x70 the temporaries are mostly a fixed 4.6 MB, and grow 9 % from 4 sequences to 8
    full_size = _tiny_eval(tmp_path, attention_implementation="cudnn", image_size=(392, 518))
    small, large = (compile_for(target, build(full_size, target.devices, batch)) for batch in (3, 8))
    assert small.batch_size == 4  # rounded up to the data axis, as the Describer does
    assert any("fmha" in call for call in small.fused_calls) and small.fits
    assert large.temp_bytes > 1.25 * small.temp_bytes
    float32 = _tiny_eval(tmp_path, attention_implementation="cudnn", compute_dtype="float32")
    with pytest.raises(compiled_module.ProgramDoesNotCompile, match="bfloat16 or float16"):
        compile_for(target, build(float32, target.devices, 2))


@pytest.mark.slow
@needs_tpu
@needs_gpu
def test_unset_attention_is_the_platforms_fused_kernel_and_xla_with_a_warning_where_it_refuses(tmp_path, monkeypatch,
                                                                                            caplog):
    """cuDNN as the unset attention on GPU, without a warning: test_command_prints_the_table_and_writes_json."""
    monkeypatch.setattr(attention, "_warned", set())
    tpu, gpu = resolve("v5e:1x1"), resolve("h100:1")
    with jax.default_matmul_precision(None):
        splash = compile_for(tpu, build(_tiny_eval(tmp_path), tpu.devices, 1))
    assert splash.attention == "default" and not caplog.records
    assert splash.fused_calls == ("splash_mha_fwd_segmented_no_residuals",)  # the forward kernel alone
    refused = compile_for(gpu, build(_tiny_eval(tmp_path, compute_dtype="float32"), gpu.devices, 1))
    assert refused.fused_calls == ()
    assert [record.getMessage().split(",")[0] for record in caplog.records] == [
        "attention on gpu: XLA's attention instead of cudnn"]
    assert "not float32 (compute_dtype='bfloat16' chooses it" in caplog.text


def test_find_batch_follows_the_memory_line_and_bisects_without_one(monkeypatch):
    """The search alone, with a stand-in compiler whose programs fit up to a batch of 44 (4 devices): with memory
    linear in the batch (100 + 10 bytes a row, 540 usable) it takes four compiles from 8, one from measured totals
    that wobble; with no memory numbers (the TPU compiler's RESOURCE_EXHAUSTED) it doubles and bisects."""
    class FakeTarget:
        count, name, devices, usable_bytes = 4, "fake:4", (), 540

    compiled_batches, linear = [], [True]

    def fake_compile(target, batch):
        compiled_batches.append(batch)
        total = 100 + 10 * batch if linear[0] else None
        return Verdict("eval_forward", target.name, 4, batch, batch, "float32", "xla", 0.0, batch <= 44,
                       total_bytes=total)

    monkeypatch.setattr(compiled_module, "compile_for", fake_compile)
    monkeypatch.setattr(compiled_module, "build", lambda config, devices, batch: batch)
    config = _recipe("configs/eval.py")
    largest, verdicts = find_batch(config, FakeTarget(), 8)
    assert largest == 44 and compiled_batches == [8, 16, 44, 48] and len(verdicts) == 4
    compiled_batches.clear()
    assert find_batch(config, FakeTarget(), 8, known=verdicts[:1])[0] == 44 and compiled_batches == [16, 44, 48]
    compiled_batches.clear()
    assert find_batch(config, FakeTarget(), 100)[0] == 44 and compiled_batches == [100, 48, 44]
    # The compiler's totals wobble: 44 needs less than 40 here; the line through all four still points at 48
    wobbly = [dataclasses.replace(fake_compile(FakeTarget(), b), total_bytes=t)
              for b, t in ((8, 180), (16, 260), (40, 500), (44, 499))]
    compiled_batches.clear()
    assert find_batch(config, FakeTarget(), 8, known=wobbly)[0] == 44 and compiled_batches == [48]
    linear[0] = False
    compiled_batches.clear()
    assert find_batch(config, FakeTarget(), 8)[0] == 44 and compiled_batches == [8, 16, 32, 64, 48, 40, 44]
    monkeypatch.setattr(compiled_module, "compile_for",
                        lambda t, batch: dataclasses.replace(fake_compile(t, batch), fits=False))
    compiled_batches.clear()
    assert find_batch(config, FakeTarget(), 8)[0] is None and compiled_batches == [8, 4]


def test_cudnn_padding_and_masks_equal_xla_attention(monkeypatch):
    """cuDNN refuses odd token counts in training: the padded call (run here by XLA's attention in cuDNN's place)
    gives exactly unpadded attention, with and without a key mask; float32 is refused."""
    seen = []

    def stand_in(q, k, v, mask=None, **lengths):
        seen.append((q.shape[1], k.shape[1], sorted(lengths)))
        if lengths:
            return jax.nn.dot_product_attention(q, k, v, implementation="xla", **lengths)
        return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla")

    monkeypatch.setattr(attention, "_cudnn_kernel", stand_in)
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.normal(size=(2, 45, 3, 16)), jnp.bfloat16) for _ in range(3))
    keys = jnp.asarray(rng.uniform(size=(2, 1, 1, 45)) > 0.4).at[..., 0].set(True)
    for mask in (None, keys):
        expected = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla").astype(jnp.float32)
        padded = attention.cudnn_attention(q, k, v, mask).astype(jnp.float32)
        np.testing.assert_allclose(padded, expected, atol=2e-2)
    assert seen == [(46, 46, ["key_value_seq_lengths", "query_seq_lengths"]), (46, 46, [])]
    with pytest.raises(ValueError, match="compute_dtype='bfloat16'"):
        attention.cudnn_attention(*(x.astype(jnp.float32) for x in (q, k, v)))


@needs_tpu
def test_fused_kernel_of_another_platform_is_refused_naming_the_setting():
    target = resolve("v5e:1x1")
    config = _recipe("configs/seq5.py:tiny,bf16", **{"model.backbone.attention_implementation": "cudnn"})
    with pytest.raises(compiled_module.ProgramDoesNotCompile, match="'cudnn' is a gpu kernel; this program is "
                                                                   "built for tpu"):
        compile_for(target, build(config, target.devices, 2))


def test_targets_are_refused_by_name():
    for name, words in (("v5e", "expected CHIP:TOPOLOGY"), ("a100-80:0", "positive integer"),
                        ("tpu9:2x2", "unknown chip 'tpu9'")):
        with pytest.raises(TargetError, match=words):
            resolve(name)


@pytest.mark.slow
@needs_gpu
def test_a_train_steps_flops_are_counted_whole_and_its_model_flops_leave_the_recomputation_out():
    """A scanned step with a fused kernel: its FLOPs are those of the same step unrolled with XLA's attention (the
    loop's body counts once, the kernel not at all), and its model FLOPs those of that step without
    rematerialisation (every block is recomputed on GPU by default)."""
    target = resolve("h100:1")

    def lowered_flops(**changes):
        program = build(_recipe("configs/seq5.py:tiny", **changes), target.devices, 2)
        return compiled_module.program_flops(program.function.lower(*program.args))

    scanned = {"model.backbone.scan_layers": True}
    as_compiled = Verdict(program="train_step", target=target.name, devices=1, batch_size=2, images_per_batch=8,
                          compute_dtype="bfloat16", attention="cudnn", compile_seconds=0.0, fits=True,
                          flops=lowered_flops(**scanned), fused_calls=("__cudnn$fmhaSoftmax",))
    verdict = report.counted(_recipe("configs/seq5.py:tiny", **scanned), target, as_compiled)
    unrolled = lowered_flops(**{"model.backbone.attention_implementation": "xla"})
    assert verdict.flops == unrolled > 1.5 * as_compiled.flops  # the tiny model's two layer pairs
    assert verdict.model_flops == lowered_flops(**{"model.backbone.attention_implementation": "xla",
                                                   "model.backbone.remat": "none"}) < 0.9 * unrolled


@pytest.mark.slow
@needs_gpu
def test_command_prints_the_table_and_writes_json(tmp_path):
    """The command end to end: eval's forward for the tiny model on one H100, cuDNN's attention where it is unset
    (no warning), its row on stdout and in the JSON, its FLOPs those of the same program with XLA's attention
    (cuDNN's custom calls count none). A bad target: test_wheel.py."""
    (tmp_path / CONFIG_FILE).write_text(config_to_json(tiny_unipr3d()) + "\n")
    out = tmp_path / "plan.json"
    command = [sys.executable, "-m", "unipr3d_jax.plan", "--config", "eval", f"--config.checkpoint={tmp_path}",
               "--config.sequence_length=2", "--config.image_size=(56, 70)"]
    run = subprocess.run(command + ["--target", "h100:1", "--batch-size", "3", "--json", str(out), "--breakdown"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    row = next(line for line in run.stdout.splitlines() if line.startswith("eval eval_forward"))
    assert row.startswith("eval eval_forward | h100:1 | 3 | bfloat16 | default [__cudnn$fmhaSoftmax] |")  # unset
    assert "| yes |" in row and "XLA's attention instead of" not in run.stderr
    result = json.loads(out.read_text())
    verdict, = result["verdicts"]
    assert verdict["fits"] and verdict["devices"] == 1 and verdict["images_per_batch"] == 6
    assert result["machine"]["versions"]["jax-cuda12-plugin"] and verdict["mfu"] is None  # no estimate on GPU
    # The roofline's: every instruction with the cuDNN kernels costed, its categories adding up to it.
    assert verdict["roofline_seconds"] > 0 and 0 < verdict["roofline_mfu"] < 1
    assert math.isclose(sum(verdict["breakdown"].values()), verdict["roofline_seconds"], rel_tol=1e-9)
    assert verdict["breakdown"]["attention kernels"] > 0 and len(verdict["costliest"]) == 10
    assert all(c["op_name"].startswith("jit(apply)/") for c in verdict["costliest"])
    assert f"  roofline {verdict['roofline_seconds'] * 1e3:.4g} ms: matmuls " in run.stdout
    with_xla = build(_tiny_eval(tmp_path, sequence_length=2, image_size=(56, 70), attention_implementation="xla"),
                     resolve("h100:1").devices, 3)
    assert verdict["flops"] == compiled_module.program_flops(with_xla.function.lower(*with_xla.args)) > 0


@needs_gpu
@pytest.mark.parametrize("arguments, error", [
    (["--config", "seq5:tiny", "--config.grad_accumulation=0"],
     "config.grad_accumulation: must be >= 1, got 0 (on h100:2)"),
    (["--config", "seq5:tiny", "--config.batch_size=0"], "config.batch_size: must be >= 1, got 0 (on h100:2)"),
    (["--config", "seq5:tiny", "--config.mesh.devices=4"],
     "config.mesh.devices: must be between 0 (all) and the 2 devices, got 4 (on h100:2)"),
    (["--config", "eval:nowhere"], "config.datasets (the --config variant): unknown ['nowhere']; choose from ["),
    (["--config", "eval", "--json", "{tmp}"], "--json {tmp}: is a directory; name a file, e.g. {tmp}/plan.json"),
    (["--config", "eval", "--json", "{tmp}/file/plan.json"], "--json {tmp}/file/plan.json: {tmp}/file is a file, not a "
                                                           "folder"),
])
def test_the_command_refuses_what_the_runs_refuse_and_an_unwritable_json_before_compiling(tmp_path, arguments, error):
    (tmp_path / "file").write_text("")
    command = [sys.executable, "-m", "unipr3d_jax.plan", "--target", "h100:2",
               *(a.replace("{tmp}", str(tmp_path)) for a in arguments)]
    run = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and run.stdout == "", run.stdout + run.stderr[-2000:]  # no table: nothing compiled
    line, = run.stderr.splitlines()
    assert line.startswith("error: " + error.replace("{tmp}", str(tmp_path))), line


def test_find_batch_says_when_it_stopped_at_its_ceiling_and_not_otherwise(monkeypatch, capsys):
    class FakeTarget:
        name, count, devices, usable_bytes, platform, chip, peak_flops = "fake:4", 4, (), 540, "gpu", "fake", {}

    largest = [None]
    monkeypatch.setattr(report, "resolve", lambda name: FakeTarget())
    for module in (report, compiled_module):
        monkeypatch.setattr(module, "build", lambda config, devices, batch: batch or 8)
        monkeypatch.setattr(module, "compile_for", lambda target, batch: Verdict(
            "eval_forward", target.name, 4, batch, batch, "float32", "xla", 0.0,
            largest[0] is None or batch <= largest[0]))
    result = report.plan(_recipe("configs/eval.py"), "eval", ["fake:4"], None, True)
    assert result["largest_batch"]["fake:4"]["largest_batch"] == compiled_module.MAX_BATCH
    assert result["largest_batch"]["fake:4"]["at_search_ceiling"] is True
    ceiling = compiled_module.MAX_BATCH
    assert (f"largest batch that fits: {ceiling}, the search's ceiling ({ceiling}): larger batches were not "
            "tried") in capsys.readouterr().err
    largest[0] = 44
    result = report.plan(_recipe("configs/eval.py"), "eval", ["fake:4"], None, True)
    assert result["largest_batch"]["fake:4"] | {"tried": None} == {"largest_batch": 44, "at_search_ceiling": False,
                                                                   "tried": None}
    assert capsys.readouterr().err.splitlines()[-1] == "eval on fake:4: largest batch that fits: 44"


def test_find_remat_compiles_the_least_recomputation_first_up_to_the_first_that_fits(monkeypatch, capsys):
    class FakeTarget:
        name, count, devices, usable_bytes, platform, chip, peak_flops = "fake:4", 4, (), 650, "gpu", "fake", {}

    memory = {"auto": 300, "none": 900, "dots": 600, "full": 300}  # bytes per device by policy
    flops = {"auto": 130.0, "none": 100.0, "dots": 104.0, "full": 130.0}
    monkeypatch.setattr(report, "resolve", lambda name: FakeTarget())
    monkeypatch.setattr(report, "build", lambda config, devices, batch: config.model.backbone.remat)
    monkeypatch.setattr(report, "compile_for", lambda target, policy: Verdict(
        "train_step", target.name, 4, 16, 64, "bfloat16", "xla", 0.0, memory[policy] <= target.usable_bytes,
        total_bytes=memory[policy]))
    monkeypatch.setattr(report, "counted", lambda config, target, verdict: dataclasses.replace(
        verdict, flops=flops[config.model.backbone.remat], model_flops=100.0))
    recipe = _recipe("configs/single_gsv.py")
    least = report.plan(recipe, "single_gsv", ["fake:4"], 16, False, find_remat=True)["least_remat"]["fake:4"]
    assert least["remat"] == "dots" and least["recomputed"] == pytest.approx(4 / 104)
    assert [v["remat"] for v in least["tried"]] == ["none", "dots"] and not least["tried"][0]["fits"]
    assert capsys.readouterr().err.splitlines()[-1] == (
        "single_gsv on fake:4 at batch 16: the least recomputation that fits is remat=dots (4% of the step's FLOPs "
        "recomputed): --config.model.backbone.remat=dots")
    FakeTarget.usable_bytes = 200
    least = report.plan(recipe, "single_gsv", ["fake:4"], 16, False, find_remat=True)["least_remat"]["fake:4"]
    assert least["remat"] is None and [v["remat"] for v in least["tried"]] == ["none", "dots", "full"]
    assert capsys.readouterr().err.splitlines()[-1].endswith("no rematerialisation policy fits (none, dots, full "
                                                             "tried)")
    with pytest.raises(ValueError, match="--find-remat: eval's forward pass has no backward pass"):
        report.plan(_recipe("configs/eval.py"), "eval", ["fake:4"], None, False, find_remat=True)
