"""Scaled dot-product attention and 2D rotary position embedding, as plain functions."""

from __future__ import annotations

import functools
import logging
import math

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec

from unipr3d_jax.sharding import DATA

_log = logging.getLogger(__name__)


def dot_product_attention(q, k, v, mask=None, implementation: str | None = None):
    """Attention with scale 1/sqrt(head_dim).

    q, k, v are (batch, tokens, heads, head_dim): the layout `jax.nn.dot_product_attention` expects. A
    (batch, heads, tokens, head_dim) array passed here would attend across heads without any error, so the
    rank and the head axis are checked. `mask` is boolean, broadcastable to (batch, heads, q_tokens, k_tokens),
    True where attention is allowed. `implementation` is "xla", "cudnn" (`cudnn_attention`), "blockwise"
    (`blockwise_attention`), "splash" (`splash_attention`, TPU) or None: `default_implementation` of the platform
    the program is built for.
    """
    if q.ndim != 4 or k.shape != v.shape or q.shape[0] != k.shape[0] or q.shape[2:] != k.shape[2:]:
        raise ValueError(f"attention expects q, k, v as (batch, tokens, heads, head_dim) with matching batch, heads "
                         f"and head_dim; got q {q.shape}, k {k.shape}, v {v.shape}")
    platform = program_platform()
    implementation = implementation or default_implementation(platform, q, k, mask)
    if implementation in FUSED_KERNEL_PLATFORM and FUSED_KERNEL_PLATFORM[implementation] != platform:
        raise ValueError(f"attention_implementation={implementation!r} is a {FUSED_KERNEL_PLATFORM[implementation]} "
                         f"kernel; this program is built for {platform}: choose 'xla', 'blockwise' or leave it unset")
    if implementation == "blockwise":
        return blockwise_attention(q, k, v, mask)
    if implementation == "splash":
        return per_data_shard(splash_attention, q, k, v, mask)
    if implementation == "cudnn":
        return per_data_shard(cudnn_attention, q, k, v, mask)
    return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=implementation)


FUSED_KERNEL_PLATFORM = {"splash": "tpu", "cudnn": "gpu"}


def default_implementation(platform: str, q, k, mask=None) -> str:
    """What an unset implementation is on `platform`: blockwise on CPU (about 3x faster than XLA's attention at
    VGGT-1B's sizes, and no (tokens, tokens) score matrix), the fused kernel on GPU (cuDNN) and TPU (splash), and XLA's
    attention where that kernel refuses these inputs, with a warning, once per reason, saying why."""
    if platform == "cpu":
        return "blockwise"
    kernel = {"gpu": "cudnn", "tpu": "splash"}.get(platform)
    if kernel is None:
        return "xla"
    refusal = fused_refusal(kernel, q, k, mask)
    if refusal is None:
        return kernel
    _warn_once(f"attention on {platform}: XLA's attention instead of {kernel}, which {refusal}")
    return "xla"


def fused_refusal(kernel: str, q, k, mask=None) -> str | None:
    """Why `kernel` ("cudnn" or "splash") cannot take these inputs, or None when it can."""
    if kernel == "cudnn":
        if q.dtype not in CUDNN_DTYPES:
            return (f"takes bfloat16 or float16, not {q.dtype} (compute_dtype='bfloat16' chooses it: the recipes' "
                    ":bf16 variant, eval's config.compute_dtype)")
        if q.shape[-1] % 8 or q.shape[-1] > CUDNN_MAX_HEAD_DIM:
            return f"takes head sizes that are multiples of 8 up to {CUDNN_MAX_HEAD_DIM}, not {q.shape[-1]}"
        return None
    if q.dtype == jnp.bfloat16 and str(jax.config.jax_default_matmul_precision) in ("highest", "float32"):
        return (f"cannot run bfloat16 under jax_default_matmul_precision="
                f"{jax.config.jax_default_matmul_precision!r} (Mosaic refuses float32 passes over bfloat16)")
    if k.shape[1] != q.shape[1]:
        return f"is self-attention only ({q.shape[1]} queries, {k.shape[1]} keys)"
    if mask is not None and _four_dimensional(mask).shape[1:3] != (1, 1):
        return f"takes key masks (batch, 1, 1, keys) only, not a mask of shape {mask.shape}"
    return None


_warned: set[str] = set()


def _warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        _log.warning(message)


def program_platform() -> str:
    """The platform of the mesh a program is traced for (`sharding.traced_on`), else JAX's default backend: a
    program built for compile-only TPU or GPU devices makes the choices of that platform."""
    device = jax.sharding.get_abstract_mesh().abstract_device
    return jax.default_backend() if device is None else device.platform


def per_data_shard(kernel, q, k, v, mask):
    """`kernel(q, k, v, mask)` on each device's rows of the batch: the fused kernels are custom calls that XLA cannot
    partition itself, so inside a program traced on a mesh they run under `jax.shard_map` over its data axis."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or DATA not in mesh.axis_names or mesh.shape[DATA] == 1:
        return kernel(q, k, v, mask)
    if q.shape[0] % mesh.shape[DATA]:
        raise ValueError(f"attention over a batch of {q.shape[0]} cannot be split over the {mesh.shape[DATA]} "
                         "devices of the data axis")
    rows = PartitionSpec(DATA)
    if mask is None:
        return jax.shard_map(lambda q, k, v: kernel(q, k, v, None), in_specs=(rows,) * 3, out_specs=rows,
                             check_vma=False)(q, k, v)
    mask = _four_dimensional(mask)
    mask_rows = rows if mask.shape[0] > 1 else PartitionSpec()
    return jax.shard_map(kernel, in_specs=(rows,) * 3 + (mask_rows,), out_specs=rows, check_vma=False)(q, k, v, mask)


CUDNN_DTYPES = (jnp.bfloat16, jnp.float16)
CUDNN_MAX_HEAD_DIM = 128  # cuDNN flash attention on every GPU (256 from Hopper on); VGGT and DINOv2 use 64


def cudnn_attention(q, k, v, mask=None):
    """cuDNN's fused flash attention (NVIDIA GPUs) through `jax.nn.dot_product_attention`, with the layout and masks
    of `dot_product_attention`. cuDNN refuses odd token counts in training and float32 inputs: tokens are padded to
    an even count (padding keys masked, padding queries dropped), and float32 is an error naming the settings that
    choose another dtype or implementation (no silent change of either)."""
    refusal = fused_refusal("cudnn", q, k, mask)
    if refusal:
        raise ValueError(f"attention_implementation='cudnn' {refusal}; or choose attention_implementation='xla'")
    tokens, keys = q.shape[1], k.shape[1]
    padded_q, padded_k = tokens + tokens % 2, keys + keys % 2
    pad = lambda x, to: jnp.pad(x, ((0, 0), (0, to - x.shape[1]), (0, 0), (0, 0)))
    lengths = {}
    if mask is not None:  # padding keys are masked; padding queries see every key (their rows are dropped)
        mask = _four_dimensional(mask)
        mask = jnp.pad(jnp.broadcast_to(mask, mask.shape[:2] + (tokens, keys)), ((0, 0), (0, 0), (0, 0),
                                                                                 (0, padded_k - keys)))
        mask = jnp.pad(mask, ((0, 0), (0, 0), (0, padded_q - tokens), (0, 0)), constant_values=True)
    elif padded_k != keys:
        lengths = dict(query_seq_lengths=jnp.full((q.shape[0],), tokens, jnp.int32),
                       key_value_seq_lengths=jnp.full((q.shape[0],), keys, jnp.int32))
    out = _cudnn_kernel(pad(q, padded_q), pad(k, padded_k), pad(v, padded_k), mask=mask, **lengths)
    return out[:, :tokens]


_cudnn_kernel = functools.partial(jax.nn.dot_product_attention, implementation="cudnn")


# Chosen by measurement (benchmarks/README.md, "VGGT-1B against the reference aggregator"): per head, blocks of up
# to 2048 queries x 2048 keys ran as fast as any other size tried at VGGT-1B's 1,041 and 5,205 tokens on CPU.
QUERY_BLOCK, KEY_BLOCK = 2048, 2048
# Below this many scores (heads x queries x keys) XLA's own attention is as fast and compiles faster.
BLOCKWISE_MIN_SCORES = 2 ** 20


def blockwise_attention(q, k, v, mask=None, query_block: int = QUERY_BLOCK, key_block: int = KEY_BLOCK):
    """Exact attention computed per head and block: queries up to `query_block` at a time, each block with an
    online softmax over the keys up to `key_block` at a time (running maximum, normaliser and weighted sum), so no
    more than (query_block, key_block) scores of one head exist at once and every matmul is a plain 2-D one. Blocks
    split the tokens evenly (padding at most a few rows); each query block is rematerialised in the backward pass.
    Shapes and `mask` as in `dot_product_attention`; small inputs take XLA's path. Masked keys get the lowest float,
    as in XLA's attention (a query with no allowed key averages them all)."""
    batch, tq, heads, dim = q.shape
    tk = k.shape[1]
    if heads * tq * tk <= BLOCKWISE_MIN_SCORES:
        return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla")
    nq, nk = -(-tq // query_block), -(-tk // key_block)
    query_block, key_block = -(-tq // nq), -(-tk // nk)
    # The scale goes on the queries, not on every score (a tenth faster on CPU at VGGT-1B's sizes).
    q_blocks = _per_head_blocks(q * jnp.asarray(1.0 / math.sqrt(dim), q.dtype), query_block, nq)
    k_blocks, v_blocks = _per_head_blocks(k, key_block, nk), _per_head_blocks(v, key_block, nk)
    allowed = _per_head_mask(mask, batch, heads, tq, tk, nq * query_block, nk * key_block)

    def key_block_step(q_block, carry, xs):
        best, total, weighted = carry
        k_block, v_block, keep = xs
        scores = jnp.matmul(q_block, k_block.T, preferred_element_type=jnp.float32)
        if keep is not None:
            scores = jnp.where(keep, scores, jnp.finfo(jnp.float32).min)
        new_best = jnp.maximum(best, scores.max(axis=-1))
        weights = jnp.exp(scores - new_best[:, None])
        rescale = jnp.exp(best - new_best)
        values = jnp.matmul(weights.astype(v_block.dtype), v_block, preferred_element_type=jnp.float32)
        return new_best, total * rescale + weights.sum(axis=-1), weighted * rescale[:, None] + values

    def one_head(args):
        q_head, k_head, v_head, mask_head = args  # mask_head: None or (1 or padded queries, padded keys)

        @jax.checkpoint
        def query_rows(xs):
            q_block, start = xs
            keep = None
            if mask_head is not None:
                rows = mask_head if mask_head.shape[0] == 1 else jax.lax.dynamic_slice_in_dim(mask_head, start,
                                                                                              query_block)
                keep = rows.reshape(rows.shape[0], nk, key_block).swapaxes(0, 1)
            carry = (jnp.full((query_block,), -jnp.inf), jnp.zeros((query_block,)), jnp.zeros((query_block, dim)))
            carry, _ = jax.lax.scan(lambda c, x: (key_block_step(q_block, c, x), None), carry,
                                    (k_head, v_head, keep))
            return (carry[2] / carry[1][:, None]).astype(q.dtype)

        return jax.lax.map(query_rows, (q_head, jnp.arange(nq) * query_block))

    out = jax.lax.map(one_head, (q_blocks, k_blocks, v_blocks, allowed))
    out = out.reshape(batch, heads, nq * query_block, dim)[:, :, :tq]
    return jnp.swapaxes(out, 1, 2)


def _per_head_blocks(x, size: int, count: int):
    """(batch, tokens, heads, dim) to (batch * heads, count, size, dim), zero-padded at the end."""
    batch, tokens, heads, dim = x.shape
    x = jnp.swapaxes(x, 1, 2).reshape(batch * heads, tokens, dim)
    return jnp.pad(x, ((0, 0), (0, count * size - tokens), (0, 0))).reshape(batch * heads, count, size, dim)


def _per_head_mask(mask, batch: int, heads: int, tq: int, tk: int, padded_queries: int, padded_keys: int):
    """The mask as (batch * heads, 1 or padded_queries, padded_keys) with the padding keys masked; None when
    nothing is masked."""
    if mask is None and padded_keys == tk:
        return None
    mask = _four_dimensional(jnp.ones((tk,), jnp.bool_) if mask is None else mask)
    rows = tq if mask.shape[2] > 1 else 1
    mask = jnp.broadcast_to(mask, (batch, heads, rows, tk)).reshape(batch * heads, rows, tk)
    return jnp.pad(mask, ((0, 0), (0, padded_queries - tq if rows > 1 else 0), (0, padded_keys - tk)))


def _four_dimensional(mask):
    """A boolean mask broadcastable to (batch, heads, queries, keys), with its leading axes made explicit."""
    mask = jnp.asarray(mask, jnp.bool_)
    return mask.reshape((1,) * (4 - mask.ndim) + mask.shape)


SPLASH_TILE = 128  # the token tile of the splash kernel's default block sizes


def splash_attention(q, k, v, mask=None, interpret: bool = False):
    """Pallas splash attention (jax.experimental.pallas.ops.tpu), the TPU kernel, with the layout and masks of
    `dot_product_attention`. Tokens are padded to a multiple of 128; padding keys, and keys a (batch, 1, 1, keys)
    mask leaves out (the frame mask's form), go to a segment of their own that no query attends to. Masks with a
    query or head axis are refused. `interpret=True` runs the kernel in Pallas's interpreter (any backend; slow)."""
    from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_kernel as kernels
    from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as masks

    batch, tokens, heads, dim = q.shape
    # The kernels' matmuls (the backward's too, traced later) take the precision in force: Mosaic refuses float32
    # passes over bfloat16 inputs ("Bad lhs type"), hence the refusal under 'highest'.
    refusal = fused_refusal("splash", q, k, mask)
    if refusal:
        raise ValueError(f"splash attention {refusal}: choose attention_implementation='xla' (or 'blockwise')")
    padded = -(-tokens // SPLASH_TILE) * SPLASH_TILE
    keys = jnp.ones((batch, tokens), jnp.bool_)
    if mask is not None:
        keys = jnp.broadcast_to(_four_dimensional(mask)[:, 0, 0], (batch, tokens))
    keys = jnp.pad(keys, ((0, 0), (0, padded - tokens)))
    segments = kernels.SegmentIds(q=jnp.zeros((batch, padded), jnp.int32), kv=(~keys).astype(jnp.int32))
    kernel = kernels.make_splash_mha(masks.MultiHeadMask([masks.FullMask((padded, padded))] * heads),
                                     head_shards=1, q_seq_shards=1, interpret=interpret)

    def head_major(x, scale=1.0):  # (batch, heads, padded, dim); the kernel does not scale the scores itself
        return jnp.pad(jnp.swapaxes(x * jnp.asarray(scale, x.dtype), 1, 2),
                       ((0, 0), (0, 0), (0, padded - tokens), (0, 0)))

    out = jax.vmap(kernel)(head_major(q, 1.0 / math.sqrt(dim)), head_major(k), head_major(v), segment_ids=segments)
    return jnp.swapaxes(out[:, :, :tokens], 1, 2)


def rope_2d(x, positions, frequency: float = 100.0):
    """Rotate x (batch, tokens, heads, head_dim) by 2D integer positions (..., tokens, 2) given as (row, col).

    The first half of each head is rotated by the row, the second half by the column. Within each half of
    size d, channel i is paired with channel i + d/2 ("rotate half") and turns at frequency^(-2j/d), j < d/2.
    Position (0, 0) leaves a token unchanged.
    """
    head_dim = x.shape[-1]
    if head_dim % 4:
        raise ValueError(f"rope_2d needs head_dim divisible by 4, got {head_dim}")
    half = head_dim // 2
    rows, cols = x[..., :half], x[..., half:]
    return jnp.concatenate([_rope_1d(rows, positions[..., 0], frequency),
                            _rope_1d(cols, positions[..., 1], frequency)], axis=-1)


def _rope_1d(x, positions, frequency):
    dim = x.shape[-1]
    inv_freq = 1.0 / (frequency ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))
    angles = (positions.astype(jnp.float32)[..., None] * inv_freq).astype(x.dtype)
    cos, sin = jnp.cos(angles)[..., None, :], jnp.sin(angles)[..., None, :]  # broadcast over heads
    first, second = x[..., : dim // 2], x[..., dim // 2:]
    # x * cos + rotate_half(x) * sin, each half on its own: no rotated copy of x to write and read
    return jnp.concatenate([first * cos - second * sin, second * cos + first * sin], axis=-1)


def patch_positions(grid_h: int, grid_w: int, num_special: int):
    """RoPE positions (tokens, 2) for one frame: special tokens at (0, 0), patch (r, c) at (r + 1, c + 1)."""
    rows, cols = jnp.meshgrid(jnp.arange(grid_h), jnp.arange(grid_w), indexing="ij")
    patches = jnp.stack([rows.reshape(-1), cols.reshape(-1)], axis=-1) + 1
    return jnp.concatenate([jnp.zeros((num_special, 2), patches.dtype), patches], axis=0)
