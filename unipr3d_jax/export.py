"""Export the descriptor model for deployment: ONNX (through jax2onnx, checked with ONNX Runtime) or a serialized
`jax.export` (StableHLO) program, each for one fixed input shape.

    python -m unipr3d_jax.export converted/unipr3d out/unipr3d.onnx --format onnx --frames 5 --image-size 392x518
    python -m unipr3d_jax.export converted/unipr3d out/unipr3d_hlo --format stablehlo --frames 1

Both take float32 images (batch, frames, height, width, 3) in [0, 1] and give float32 descriptors (batch, D). The
batch, the number of frames and the image size are fixed at export time; export once per shape you serve. The
exports compute in float32 and hold no frame mask (every frame is real) and no dropout. An existing output is
refused unless `--overwrite` is given (never the checkpoint itself); the export is written beside the output under a
temporary name and moved into place once complete, so a failure leaves nothing behind.

- ONNX: the weights are constants of the graph (in `<name>.data` beside it when they exceed protobuf's 2 GB).
- StableHLO: a folder with `program.bin` (`jax.export.Exported.serialize()`) and `weights.safetensors` (the
  variables' leaves, passed as the program's first argument, in the order of their keys); running it needs jax and
  safetensors only, not this package:

      exported = jax.export.deserialize(open("out/unipr3d_hlo/program.bin", "rb").read())
      weights = safetensors.numpy.load_file("out/unipr3d_hlo/weights.safetensors")
      descriptors = exported.call([weights[k] for k in sorted(weights)], images)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from unipr3d_jax.cli import add_batch_size, add_image_size, first_line, positive_int
from unipr3d_jax.locations import absolute, files_under, is_bucket, local_file, location, remove_tree, upload
from unipr3d_jax.staging import staging_path
from unipr3d_jax.weights.hub import HUB_PREFIX

FORMATS = ("onnx", "stablehlo")
ONNX_INLINE_LIMIT = 2**31 - 2**26  # protobuf's 2 GB limit, less room for the graph itself
PROGRAM_FILE, WEIGHTS_FILE = "program.bin", "weights.safetensors"
TOLERANCE = 1e-4  # largest difference from the JAX model, in float32, that the command accepts


def descriptor_function(model, variables):
    """images -> descriptors, the weights closed over (constants of the exported program)."""
    return lambda images: model.apply(variables, images)


def export_onnx(model, variables, out: Path, input_shape: tuple[int, ...]) -> None:
    try:
        import onnx
        from jax2onnx import to_onnx
    except ImportError:
        raise ValueError("ONNX export needs jax2onnx and onnxruntime: pip install 'unipr3d-jax[export]'") from None
    forward = descriptor_function(model, variables)
    # Traced once first, so the interpolated position embedding's program is traced before jax2onnx replaces
    # jax.image.resize during its own trace (dinov2.interpolate_pos_embed computes it on the spot from the cache).
    jax.eval_shape(forward, jax.ShapeDtypeStruct(input_shape, jnp.float32))
    graph = to_onnx(forward, [input_shape], return_mode="proto")
    out.parent.mkdir(parents=True, exist_ok=True)
    external = sum(np.asarray(leaf).nbytes for leaf in jax.tree.leaves(variables)) > ONNX_INLINE_LIMIT
    onnx.save_model(graph, str(out), save_as_external_data=external, all_tensors_to_one_file=True,
                    location=f"{out.name}.data")


def run_onnx(path: Path, images: np.ndarray) -> np.ndarray:
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(None, {session.get_inputs()[0].name: images})[0]


def _ordered_leaves(variables) -> dict[str, np.ndarray]:
    """The variables' leaves keyed by a zero-padded position: sorted keys give them back in pytree order."""
    leaves = jax.tree.leaves(variables)
    return {f"{i:05d}": np.asarray(leaf) for i, leaf in enumerate(leaves)}


def export_stablehlo(model, variables, out: Path, input_shape: tuple[int, ...]) -> None:
    from safetensors import SafetensorError
    from safetensors.numpy import save_file

    treedef = jax.tree.structure(variables)

    def program(leaves, images):
        return model.apply(jax.tree.unflatten(treedef, leaves), images)

    weights = _ordered_leaves(variables)
    leaves = [jax.ShapeDtypeStruct(w.shape, w.dtype) for w in weights.values()]
    exported = jax.export.export(jax.jit(program))(leaves, jax.ShapeDtypeStruct(input_shape, jnp.float32))
    out.mkdir(parents=True, exist_ok=True)
    try:
        save_file(weights, str(out / WEIGHTS_FILE))
    except SafetensorError as error:  # safetensors' word for a failed write (a full disk)
        raise OSError(str(error)) from error
    (out / PROGRAM_FILE).write_bytes(exported.serialize())


def run_stablehlo(folder: Path, images: np.ndarray) -> np.ndarray:
    from safetensors.numpy import load_file

    folder = location(folder, "StableHLO folder")
    exported = jax.export.deserialize(bytearray((folder / PROGRAM_FILE).read_bytes()))
    with local_file(folder / WEIGHTS_FILE) as local:
        weights = load_file(str(local))
    return np.asarray(exported.call([weights[k] for k in sorted(weights)], images))


def _outputs(out: Path, fmt: str) -> list[Path]:
    return [out, out.with_name(f"{out.name}.data")] if fmt == "onnx" else [out]


def check_output(out, checkpoint, fmt: str, overwrite: bool = False) -> Path:
    """`out` as an absolute path, after refusing an existing output (unless `overwrite`) and the checkpoint itself."""
    out = absolute(location(out, "out"))
    if not str(checkpoint).startswith(HUB_PREFIX) and not is_bucket(out) and not is_bucket(location(checkpoint)):
        source = Path(checkpoint).resolve()
        for path in _outputs(out, fmt):
            resolved = path.resolve()
            if resolved == source or source in resolved.parents or resolved in source.parents:
                raise ValueError(f"{path}: is, or holds, the checkpoint being exported; choose another output")
    existing = [str(p) for p in _outputs(out, fmt) if p.exists() or (not is_bucket(p) and p.is_symlink())]
    if existing and not overwrite:
        raise FileExistsError(f"{', '.join(existing)}: already exists; choose a new output or pass --overwrite")
    return out


@contextlib.contextmanager
def _staged(out: Path):
    """Where to write the export (a path in a fresh folder beside `out`, under `out`'s name); once the block ends
    without error, what was written there replaces its namesakes beside `out`. The folder is removed either way, and
    one a killed export left is removed by the next (`staging`). In a bucket, the folder is a local temporary one,
    uploaded file by file once the block ends: an .onnx file after its .data, a StableHLO program after its
    weights, so that a stopped upload leaves no file that reads as a whole export."""
    if is_bucket(out):
        with tempfile.TemporaryDirectory(prefix="unipr3d-export-") as folder:
            yield Path(folder) / out.name
            for entry in sorted(Path(folder).iterdir(), reverse=True):
                target = out.parent / entry.name
                remove_tree(target)
                files = files_under(entry) if entry.is_dir() else [entry]
                for file in sorted(files, key=lambda f: f.name == PROGRAM_FILE):
                    upload(file, target / file.relative_to(entry) if entry.is_dir() else target)
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = staging_path(out)
    staging.mkdir()
    try:
        yield staging / out.name
        for entry in sorted(staging.iterdir()):
            target = out.parent / entry.name
            if target.is_dir() and not target.is_symlink():  # a folder cannot be replaced by one rename
                aside = staging.with_name(f"{staging.name}-replaced")
                target.rename(aside)
                entry.rename(target)
                shutil.rmtree(aside)
            else:
                os.replace(entry, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def export(checkpoint, out, fmt: str, frames: int, size_hw, batch_size: int = 1, seed: int = 0,
           overwrite: bool = False) -> dict:
    """Exports, runs the export and the JAX model on the same random images, and returns what it measured."""
    from unipr3d_jax import load_unipr3d

    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    out = check_output(out, checkpoint, fmt, overwrite)  # before loading: that takes minutes at full size
    model, variables = load_unipr3d(checkpoint, compute_dtype="float32")
    shape = (batch_size, frames, *size_hw, 3)
    images = np.random.default_rng(seed).uniform(size=shape).astype(np.float32)
    try:
        with jax.default_matmul_precision("highest"), _staged(out) as staged:
            if fmt == "onnx":
                export_onnx(model, variables, staged, shape)
                got = run_onnx(staged, images)
            else:
                export_stablehlo(model, variables, staged, shape)
                got = run_stablehlo(staged, images)
            expected = np.asarray(jax.jit(descriptor_function(model, variables))(images))
    except OSError as error:
        raise OSError(f"{out}: not written ({first_line(error)}); nothing of it was left behind") from error
    return {"format": fmt, "input_shape": list(shape), "descriptor_dim": int(expected.shape[1]),
            "max_abs_difference": float(np.abs(got - expected).max())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.export", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="a model directory or a UniPR-3D checkpoint (as load_unipr3d takes)")
    parser.add_argument("out", help="the .onnx file, or the StableHLO folder")
    parser.add_argument("--format", choices=FORMATS, required=True)
    parser.add_argument("--frames", type=positive_int, default=1, help="frames per item, fixed in the export")
    add_image_size(parser, (392, 518))
    add_batch_size(parser, 1)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output (never the checkpoint)")
    args = parser.parse_args(argv)
    try:
        report = export(args.checkpoint, args.out, args.format, args.frames, args.image_size, args.batch_size,
                        overwrite=args.overwrite)
    except (ValueError, OSError, NotImplementedError) as error:  # NotImplementedError: an operator jax2onnx lacks
        print(f"error: {first_line(error)}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    if report["max_abs_difference"] > TOLERANCE:
        print(f"error: {args.out} gives descriptors {report['max_abs_difference']:.3g} from the JAX model's (over "
              f"{TOLERANCE:g}); do not deploy it", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
