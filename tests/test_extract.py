"""The image-file entry point `python -m unipr3d_jax.extract`."""

import jax
import numpy as np
import pytest

from unipr3d_jax import load_backbone
from unipr3d_jax.data.decode import load_image
from unipr3d_jax.data.synthetic import CONDITIONS, Street, render
from unipr3d_jax.extract import main as extract_main


@pytest.mark.slow
def test_sequence_features_equal_a_direct_forward(tmp_path, fixtures_dir):
    import cv2

    checkpoint = fixtures_dir / "vggt_tiny.safetensors"
    street = Street.random(100.0, 5)
    paths = [tmp_path / f"street_{i:02d}.png" for i in range(3)]
    for i, path in enumerate(paths):
        cv2.imwrite(str(path), render(street, 20.0 + 3 * i, CONDITIONS["day"], (28, 42))[..., ::-1])
    assert extract_main([*map(str, paths), "--checkpoint", str(checkpoint), "--image-size", "28x42", "--layers", "all",
                         "--out", str(tmp_path / "features.npz")]) == 0
    saved = np.load(tmp_path / "features.npz")
    frames = np.stack([load_image(p, (28, 42)) for p in paths])
    assert frames.min() >= 0 and frames.max() <= 1 and frames.std() > 0.1
    model, variables = load_backbone(checkpoint)
    direct = jax.jit(model.apply, static_argnames="return_layers")(variables, frames[None], return_layers="all")
    assert saved["layers"].shape == (2, 1, 3, 5 + 6, 128)
    np.testing.assert_allclose(saved["layers"], direct["layers"], atol=1e-5)
    np.testing.assert_allclose(saved["dino_cls"], direct["dino_cls"], atol=1e-5)


def test_extract_separate_frames_and_bad_files(tmp_path, fixtures_dir, capsys):
    import cv2

    image = (np.random.default_rng(0).uniform(size=(40, 50, 3)) * 255).astype(np.uint8)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), image)
    out = tmp_path / "f.npz"
    checkpoint = str(fixtures_dir / "vggt_tiny.safetensors")
    assert extract_main([str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--checkpoint", checkpoint,
                         "--image-size", "28x28", "--separate", "--out", str(out)]) == 0
    cls = np.load(out)["dino_cls"]
    assert cls.shape == (2, 1, 64)
    np.testing.assert_allclose(cls[0], cls[1], atol=1e-6)  # identical files, independent sequences

    (tmp_path / "broken.png").write_bytes(b"not an image")
    assert extract_main([str(tmp_path / "broken.png"), "--checkpoint", checkpoint, "--image-size", "28x28",
                         "--out", str(out)]) == 1
    assert "broken.png: not a decodable image" in capsys.readouterr().err


def test_the_attention_option_reaches_the_model(tmp_path, fixtures_dir, capsys):
    image = tmp_path / "street.png"
    import cv2

    cv2.imwrite(str(image), render(Street.random(100.0, 5), 20.0, CONDITIONS["day"], (28, 42))[..., ::-1])
    command = [str(image), "--checkpoint", str(fixtures_dir / "vggt_tiny.safetensors"), "--image-size", "28x42",
               "--out", str(tmp_path / "features.npz")]
    assert extract_main(command + ["--attention", "xla"]) == 0
    capsys.readouterr()
    assert extract_main(command + ["--attention", "splash"]) == 1
    assert "'splash' is a tpu kernel; this program is built for cpu" in capsys.readouterr().err
