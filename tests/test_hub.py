"""hf:// checkpoints, read offline from a cache laid out as huggingface_hub lays it out (no network in tests)."""

import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

COMMIT = "0123456789abcdef0123456789abcdef01234567"


def _fake_cache(cache, fixtures_dir) -> Path:
    """models--facebook--VGGT-1B with refs/main naming a snapshot whose model.safetensors links to a blob named by
    its sha256 (a file in Git LFS); returns the blob."""
    repo = cache / "models--facebook--VGGT-1B"
    (repo / "blobs").mkdir(parents=True)
    source = fixtures_dir / "vggt_tiny.safetensors"
    blob = repo / "blobs" / hashlib.sha256(source.read_bytes()).hexdigest()
    shutil.copy(source, blob)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(COMMIT)
    (repo / "snapshots" / COMMIT).mkdir(parents=True)
    os.symlink(f"../../blobs/{blob.name}", repo / "snapshots" / COMMIT / "model.safetensors")
    return blob


def _hub_env(tmp_path):
    return dict(os.environ, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(tmp_path / "cache"), HF_HOME=str(tmp_path / "home"),
                XDG_CACHE_HOME=str(tmp_path / "xdg"))


def test_loader_and_converter_read_hf_checkpoints_from_the_offline_cache(tmp_path, fixtures_dir):
    _fake_cache(tmp_path / "cache", fixtures_dir)
    script = textwrap.dedent(f"""
        import jax, numpy as np, pytest
        from unipr3d_jax import load_backbone
        from unipr3d_jax.convert import main
        _, from_hub = load_backbone("hf://facebook/VGGT-1B")
        _, local = load_backbone({str(fixtures_dir / "vggt_tiny.safetensors")!r})
        assert jax.tree.all(jax.tree.map(np.array_equal, from_hub, local))
        assert main(["hf://facebook/VGGT-1B/model.safetensors", {str(tmp_path / "converted")!r}]) == 0
        with pytest.raises(ValueError, match="model.pt of facebook/VGGT-1B is not in the Hugging Face cache"):
            load_backbone("hf://facebook/VGGT-1B/model.pt")
        with pytest.raises(ValueError, match="expected hf://owner/name"):
            load_backbone("hf://VGGT-1B")
        print("hub ok")
    """)
    finished = subprocess.run([sys.executable, "-c", script], env=_hub_env(tmp_path), capture_output=True, text=True,
                              timeout=300)
    assert finished.returncode == 0 and "hub ok" in finished.stdout, finished.stderr[-3000:]
    assert (tmp_path / "converted" / "config.json").is_file()


def test_a_cached_file_damaged_with_its_size_and_time_kept_is_refused_naming_it(tmp_path, fixtures_dir):
    blob = _fake_cache(tmp_path / "cache", fixtures_dir)
    script = textwrap.dedent("""
        import sys
        from unipr3d_jax.weights.hub import checkpoint_path
        try:
            print("path", checkpoint_path("hf://facebook/VGGT-1B"))
        except ValueError as error:
            print("refused", error)
    """)

    def load():
        return subprocess.run([sys.executable, "-c", script], env=_hub_env(tmp_path), capture_output=True, text=True,
                              timeout=120, check=True).stdout

    assert load().startswith("path ")
    before = blob.stat()
    damaged = bytearray(blob.read_bytes())
    damaged[len(damaged) // 2] ^= 1  # one bit, as bit rot flips it: the size, name and modification time unchanged
    blob.write_bytes(bytes(damaged))
    os.utime(blob, ns=(before.st_atime_ns, before.st_mtime_ns))
    assert blob.stat().st_mtime_ns == before.st_mtime_ns and blob.stat().st_size == before.st_size
    assert load().strip() == (f"refused {blob}: the cached copy of model.safetensors of facebook/VGGT-1B is damaged "
                              f"(its sha256 is {hashlib.sha256(damaged).hexdigest()}, not the one its blob is named "
                              "by); delete it to download it again")
