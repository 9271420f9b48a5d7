"""The planner's roofline estimate (unipr3d_jax.plan.roofline) on small programs compiled by XLA's own GPU and TPU
compilers: each instruction's FLOPs and bytes against hand-computed ones, the fused attention kernels costed from
their shapes, loops counted as often as they run, the breakdown adding up to the estimate, and the estimate beside
libtpu's own for programs without kernels."""

import math

import jax
import jax.numpy as jnp
import pytest
from jax.sharding import SingleDeviceSharding

from unipr3d_jax.plan import roofline
from unipr3d_jax.plan.compiled import not_kept
from unipr3d_jax.plan.targets import GPU_EXTRA, TPU_EXTRA, compiler_installed, rates_of_device, resolve

needs_tpu = pytest.mark.skipif(not compiler_installed("tpu"),
                               reason=f"XLA's TPU compiler is not installed: pip install 'unipr3d-jax[{TPU_EXTRA}]'")
needs_gpu = pytest.mark.skipif(not compiler_installed("gpu"),
                               reason=f"XLA's GPU compiler is not installed: pip install 'unipr3d-jax[{GPU_EXTRA}]'")
BF16 = 2  # bytes


def _compiled(target_name: str, function, *shapes):
    target = resolve(target_name)
    here = SingleDeviceSharding(target.devices[0])
    args = [jax.ShapeDtypeStruct(shape, dtype, sharding=here) for shape, dtype in shapes]
    with not_kept():  # a compile-only program cannot be read back from the persistent cache
        return target, jax.jit(function).lower(*args).compile(dict(target.compiler_options))


def _costs(target, compiled):
    return roofline.estimate(compiled.as_text(), roofline.chip(target))


@needs_gpu
def test_a_matmul_and_an_elementwise_fusion_cost_their_hand_computed_rooflines():
    m, k, n = 256, 512, 1024
    target, compiled = _compiled("h100:1", lambda a, b, c: jnp.tanh(a @ b) * 2 + c,
                                 ((m, k), jnp.bfloat16), ((k, n), jnp.bfloat16), ((m, n), jnp.bfloat16))
    chip = roofline.chip(target)
    costs = _costs(target, compiled)
    matmul, = [c for c in costs if c.category == roofline.MATMUL]
    assert matmul.flops == 2 * m * k * n and matmul.bytes == (m * k + k * n + m * n) * BF16
    assert matmul.seconds == max(matmul.flops / 9.89e14, matmul.bytes / chip.memory_bandwidth)
    fusion, = [c for c in costs if c.category == roofline.FUSION]
    assert fusion.flops == 0 and fusion.bytes == 3 * m * n * BF16  # the product and c in, the result out
    assert fusion.seconds == fusion.bytes / chip.memory_bandwidth
    assert matmul.op_name.endswith("/dot_general") and fusion.op_name.endswith("/add")  # XLA's op metadata


@needs_gpu
def test_a_cudnn_attention_call_costs_its_matmuls_from_its_shapes_forward_and_backward():
    batch, tokens, heads, head_dim = 2, 256, 4, 64
    q = ((batch, tokens, heads, head_dim), jnp.bfloat16)

    def attention(q, k, v):
        return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")

    def gradient(q, k, v):
        return jax.grad(lambda q: attention(q, k, v).astype(jnp.float32).sum())(q)

    one_matmul = 2 * batch * heads * tokens * tokens * head_dim
    array = batch * tokens * heads * head_dim * BF16
    target, compiled = _compiled("h100:1", attention, q, q, q)
    kernel, = [c for c in _costs(target, compiled) if c.category == roofline.ATTENTION]
    assert kernel.flops == 2 * one_matmul and kernel.bytes == 4 * array  # q, k, v in, o out
    assert kernel.seconds == max(kernel.flops / 9.89e14, kernel.bytes / roofline.chip(target).memory_bandwidth)
    target, compiled = _compiled("h100:1", gradient, q, q, q)
    forward, backward = sorted((c for c in _costs(target, compiled) if c.category == roofline.ATTENTION),
                               key=lambda c: c.flops)
    assert forward.flops == 2 * one_matmul and backward.flops == 5 * one_matmul


@needs_gpu
def test_a_loop_counts_each_run_and_reads_its_slice_of_the_stacked_weights():
    layers, width = 6, 128

    def stacked(x, w):
        return jax.lax.scan(lambda carry, layer: (jnp.tanh(carry @ layer), None), x, w)[0]

    target, compiled = _compiled("h100:1", stacked, ((width, width), jnp.float32),
                                 ((layers, width, width), jnp.float32))
    costs = _costs(target, compiled)
    matmul, = [c for c in costs if c.category == roofline.MATMUL]
    assert matmul.runs == layers and matmul.flops == 2 * width ** 3
    assert matmul.seconds == layers * max(matmul.flops / 4.947e14,
                                          matmul.bytes / roofline.chip(target).memory_bandwidth)
    assert max(c.bytes for c in costs if c.runs == layers) < layers * width * width * 4  # a slice, not the stack
    shares = roofline.breakdown(costs)
    assert list(shares) == list(roofline.CATEGORIES)
    assert math.isclose(sum(shares.values()), sum(c.seconds for c in costs), rel_tol=1e-12)
    assert roofline.costliest(costs, 1)[0].seconds == max(c.seconds for c in costs)


def test_a_tpu_layouts_tiles_pad_the_two_most_minor_dimensions():
    """What splash's inputs occupy: (batch, heads, tokens, 64) in 8 x 128 tiles moves 1,048 rows of 128 lanes per
    head (with the tokens minor, 1,152 lanes of 64 rows); without a tiled layout (GPU) the array's own size."""
    head_major = "bf16[10,16,1041,64]{3,2,1,0:T(8,128)(2,1)}"
    assert roofline.shape_bytes(head_major) == 10 * 16 * 1048 * 128 * BF16
    assert roofline.shape_bytes("bf16[10,16,1041,64]{2,3,1,0:T(8,128)(2,1)}") == 10 * 16 * 1152 * 64 * BF16  # tokens minor
    assert roofline.shape_bytes("(f32[5205,32]{0,1:T(8,128)}, s32[]{:T(128)})") == 5248 * 32 * 4 + 4
    assert roofline.shape_bytes("bf16[10,16,1041,64]{3,2,1,0}") == 10 * 16 * 1041 * 64 * BF16


def test_an_asynchronous_copy_into_vmem_moves_its_bytes_once_and_what_it_brought_is_read_on_chip():
    """libtpu's prefetches: a copy-start's output tuple holds its source again and a slice-start's its whole
    operand; each moves the destination's bytes through HBM once, and the VMEM (S(1)) arrays cost no HBM traffic."""
    weights, vmem = "f32[2048,1024]{1,0:T(8,128)}", "{1,0:T(8,128)S(1)}"
    module = f"""HloModule prefetch

ENTRY %main (p: f32[2048,1024]) -> (f32[2048,1024], f32[256,1024]) {{
  %p = {weights} parameter(0)
  %copy-start = (f32[2048,1024]{vmem}, {weights}, u32[]{{:S(2)}}) copy-start(%p)
  %copy-done = f32[2048,1024]{vmem} copy-done(%copy-start)
  %slice-start = (({weights}), f32[256,1024]{vmem}, s32[]{{:S(2)}}) slice-start(%p), slice={{[0:256], [0:1024]}}
  %slice-done = f32[256,1024]{vmem} slice-done(%slice-start)
  %negate = f32[256,1024]{vmem} negate(%slice-done)
  ROOT %t = (f32[2048,1024]{vmem}, f32[256,1024]{vmem}) tuple(%copy-done, %negate)
}}
"""
    v5e = roofline.Chip({"bfloat16": 1.97e14}, 8.19e11, 2e11, "tpu")
    costs = {c.name: c.bytes for c in roofline.estimate(module, v5e)}
    assert costs == {"copy-start": 2048 * 1024 * 4, "slice-start": 256 * 1024 * 4, "negate": 0}
    assert roofline.shape_bytes(f"f32[256,1024]{vmem}") == 0


@needs_tpu
def test_a_tpu_loop_without_a_known_trip_count_runs_as_its_condition_says():
    """libtpu drops the loop's known_trip_count: the count is read from its `counter < 24` condition."""
    def stacked(x, w):
        return jax.lax.scan(lambda carry, layer: (jnp.tanh(carry @ layer), None), x, w)[0]

    target, compiled = _compiled("v5e:1x1", stacked, ((512, 512), jnp.bfloat16), ((24, 512, 512), jnp.bfloat16))
    assert '"known_trip_count"' not in compiled.as_text()  # (the test's name is in the metadata)
    costs = _costs(target, compiled)
    assert sum(c.flops * c.runs for c in costs if c.category == roofline.MATMUL) == 24 * 2 * 512 ** 3


@needs_tpu
@pytest.mark.parametrize("function, shapes", [
    (lambda a, b, c: jnp.tanh(a @ b) * 2 + c, [((2048, 2048), jnp.bfloat16)] * 3),
    (lambda a, c: jnp.exp(a) * c + 1, [((1 << 24,), jnp.float32)] * 2),
])
def test_on_tpu_without_kernels_the_estimate_is_within_30_percent_under_libtpus(function, shapes):
    """libtpu's roofline takes about 90 % of the datasheet's memory bandwidth (737 of 819 GB/s on v5e) and adds a
    little per instruction: ours is 7 to 25 % lower on these programs."""
    target, compiled = _compiled("v5e:1x1", function, *shapes)
    ours = sum(c.seconds for c in _costs(target, compiled))
    theirs = compiled.cost_analysis()["optimal_seconds"]
    assert 0.7 * theirs <= ours <= theirs, (ours, theirs)


@needs_tpu
def test_a_splash_call_costs_its_padded_tokens_and_a_head_dim_of_the_mxus_width():
    """1,041 tokens run as 1,152 (the kernel's blocks of 128), head_dim 64 as 128 (the MXU's lanes); the gradient of
    the queries alone runs the forward kernel (with residuals) and the dq kernel (three matmuls)."""
    from unipr3d_jax.attention import splash_attention

    def gradient(q, k, v):
        return jax.grad(lambda q: splash_attention(q, k, v).astype(jnp.float32).sum())(q)

    q = ((2, 1041, 4, 64), jnp.bfloat16)
    with jax.default_matmul_precision("default"):  # the suite's "highest" has no bfloat16 kernel
        target, compiled = _compiled("v5e:1x1", gradient, q, q, q)
    kernels = {c.name.split("_segmented")[0]: c.flops for c in _costs(target, compiled)
               if c.category == roofline.ATTENTION}
    one_matmul = 2 * 2 * 4 * 1152 * 1152 * 128
    assert kernels == {"splash_mha_fwd": 2 * one_matmul, "splash_mha_dq": 3 * one_matmul}


def test_a_real_device_finds_its_targets_rates_by_the_kind_it_reports():
    """What the GPU suite prices its measured programs with: the entry whose device_kinds hold the device's kind
    (an H200 by its own memory bandwidth, not an H100's), nothing for a kind no entry lists."""
    name, rates = rates_of_device("NVIDIA H200")
    assert name == "h200" and rates.platform == "gpu" and rates.memory_bandwidth == 4.8e12
    assert rates.matmul_peak("bf16") == 9.89e14
    name, rates = rates_of_device("TPU v5 lite")
    assert (name, rates.platform, rates.memory_bandwidth, rates.matmul_peak("bf16")) == ("v5e", "tpu", 8.19e11, 1.97e14)
    assert rates_of_device("cpu") is None and rates_of_device("NVIDIA H100 PCIe") is None


@needs_gpu
def test_an_all_reduce_costs_a_rings_traffic_over_the_devices_it_spans():
    """A sum over a batch split across 4 H100s: one all-reduce of the (features,) partial sums, 2 (n - 1) / n of its
    bytes over NVLink, n read from the mesh axes its replica groups name."""
    from jax.sharding import NamedSharding, PartitionSpec

    target = resolve("h100:4")
    mesh = jax.sharding.Mesh(target.devices, ("data",), axis_types=(jax.sharding.AxisType.Auto,))
    rows = jax.ShapeDtypeStruct((4096, 8192), jnp.float32, sharding=NamedSharding(mesh, PartitionSpec("data")))
    with not_kept():
        compiled = jax.jit(lambda x: x.sum(axis=0), out_shardings=NamedSharding(mesh, PartitionSpec())).lower(
            rows).compile(dict(target.compiler_options))
    reduce, = [c for c in _costs(target, compiled) if c.category == roofline.COLLECTIVE]
    assert reduce.seconds == pytest.approx(2 * 3 / 4 * 8192 * 4 / target.interconnect_bandwidth)
