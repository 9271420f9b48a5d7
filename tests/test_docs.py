"""What the README and the benchmark page say is what the code does: the README's commands and snippet run as
written, and the benchmark tables are those of the JSON results."""

import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from unipr3d_jax import load_unipr3d

REPO = Path(__file__).parent.parent


def _blocks(language: str, section: str) -> list[str]:
    text = (REPO / "README.md").read_text()
    body = text.split(f"## {section}\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(rf"```{language}\n(.*?)```", body, re.DOTALL)


@pytest.mark.slow
def test_the_readme_describes_images_as_written(tmp_path, fixtures_dir, monkeypatch):
    # The released multi-frame checkpoint is a Lightning .ckpt; the tiny reference model stands in for it.
    state = {f"model.{k}": torch.from_numpy(v) for k, v in load_file(fixtures_dir / "unipr3d_tiny.safetensors").items()}
    torch.save({"state_dict": state, "hyper_parameters": {"lora_alpha": 8}}, tmp_path / "unipr3d_multiframe.ckpt")
    (convert,) = _blocks("bash", "Describe images")
    command = convert.strip().replace(".venv/bin/python", sys.executable)
    subprocess.run(command, shell=True, cwd=tmp_path, check=True)

    (snippet,) = _blocks("python", "Describe images")
    images = np.random.default_rng(0).uniform(size=(2, 3, 42, 56, 3)).astype(np.float32)
    monkeypatch.chdir(tmp_path)
    namespace = {"images": images}
    exec(snippet, namespace)
    model, variables = load_unipr3d(tmp_path / "unipr3d_multiframe.ckpt")
    np.testing.assert_allclose(namespace["descriptors"], jax.jit(model.apply)(variables, images), rtol=0,
                               atol=1e-6)
    assert namespace["descriptors"].shape == (2, model.config.descriptor_dim)


def test_benchmark_tables_are_those_of_the_results():
    result = subprocess.run([sys.executable, str(REPO / "benchmarks" / "tables.py"), "--check"], capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr
