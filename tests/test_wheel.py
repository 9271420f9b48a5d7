"""The built wheel as a user gets it: installed into a fresh environment and run from outside the checkout, its
console scripts start, and the recipes of configs/ run by name from inside the package."""

import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the environment's bin folder, a working folder outside the checkout). The environment sees this one's
    dependencies through a path entry, but not its editable install of the project (a path entry's own .pth files
    are not read)."""
    root = tmp_path_factory.mktemp("wheel")
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                            str(root / "dist"), str(REPO)], check=True, capture_output=True, text=True, timeout=300)
    assert "Warning" not in built.stdout + built.stderr, built.stderr[-3000:]  # e.g. setuptools' undeclared packages
    (wheel,) = (root / "dist").glob("unipr3d_jax-*.whl")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root / "env")], check=True, timeout=120)
    python = root / "env" / "bin" / "python"
    purelib = subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    (Path(purelib) / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, capture_output=True, timeout=300)
    work = root / "work"
    work.mkdir()
    located = subprocess.run([python, "-c", "import unipr3d_jax; print(unipr3d_jax.__file__)"], cwd=work,
                             check=True, capture_output=True, text=True).stdout
    assert located.startswith(purelib), located  # the wheel's copy, not the checkout
    return root / "env" / "bin", work


def _run(installed, script, *args):
    bin_folder, work = installed
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # One device, as a user has (conftest.py asks for 8); other XLA flags, such as an ISA cap, are kept.
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_force_host_platform_device_count"))
    return subprocess.run([str(bin_folder / script), *args], cwd=work, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("script", ["unipr3d-eval", "unipr3d-demo", "unipr3d-convert", "unipr3d-search",
                                    "unipr3d-extract", "unipr3d-train", "unipr3d-plan"])
def test_every_console_script_starts(installed, script):
    finished = _run(installed, script, "--help")
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert "config" in finished.stdout + finished.stderr or "usage" in finished.stdout


@pytest.mark.parametrize("recipe", ["seq5", "seq5:bf16", "single_gsv"])
def test_training_recipes_run_by_name(installed, recipe):
    finished = _run(installed, "unipr3d-train", "--config", recipe, "--config.data.root=/nonexistent")
    assert finished.returncode == 2 and "config.data.root: /nonexistent is not a directory" in finished.stderr, \
        finished.stderr[-2000:]


def test_an_unknown_recipe_is_refused(installed):
    unknown = _run(installed, "unipr3d-train", "--config", "seq6")
    assert unknown.returncode == 2 and "seq6: no such config file, nor one of the packaged recipes" in unknown.stderr


def test_planner_reads_its_packaged_target_facts(installed):
    finished = _run(installed, "unipr3d-plan", "--config", "eval", "--target", "tpu9:1")
    assert finished.returncode == 2, finished.stderr[-2000:]
    assert "unknown chip 'tpu9'; known: ['v5e:<topology>', 'v5p:<topology>', 'v6e:<topology>', 'h100:<count>', " \
           "'h200:<count>', 'a100-80:<count>', 'rtx4090:<count>']" in finished.stderr.strip().splitlines()[-1]  # one line, exit 2


def test_eval_uses_its_packaged_defaults_on_precomputed_descriptors(installed):
    work = installed[1]
    rng = np.random.default_rng(0)
    database = rng.normal(size=(27592, 8)).astype(np.float32)  # the bundled Nordland lists' sizes
    queries = database[10 * np.arange(2760)] + 0.01
    np.savez(work / "descriptors.npz", database=database, queries=queries)
    finished = _run(installed, "unipr3d-eval", "--config.datasets=nordland", "--config.descriptors=descriptors.npz",
                    "--config.workdir=out")
    assert finished.returncode == 0, finished.stderr[-2000:]
    results = json.loads((work / "out" / "results.json").read_text())["nordland"]
    assert results["num_queries"] == 2760 and results["R@1"] == 100.0
