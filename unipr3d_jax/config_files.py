"""Config files as `train.py --config` and `eval.py --config` read them: `path/to/file.py[:variant]`, a module with
`get_config(variant)` (or `get_config()` when no variant is given), or the name of a recipe shipped with the package
(`seq5`, `seq5:bf16`, `eval:nordland`): the files of the repository's top-level configs/ folder."""

from __future__ import annotations

import importlib.resources
import importlib.util
import os
from pathlib import Path

RECIPES = "unipr3d_jax.configs"  # configs/, installed under this name (pyproject.toml's package-dir)


def recipe_names() -> list[str]:
    return sorted(f.name[:-3] for f in importlib.resources.files(RECIPES).iterdir()
                  if f.name.endswith(".py") and not f.name.startswith("_"))


def resolve_config(spec: str | os.PathLike) -> str:
    """`spec` with a recipe name replaced by its file's path; a path is kept as given."""
    name, colon, variant = str(spec).partition(":")
    if Path(name).is_file():
        return str(spec)
    if name in recipe_names():
        return f"{importlib.resources.files(RECIPES) / f'{name}.py'}{colon}{variant}"
    raise FileNotFoundError(f"{name}: no such config file, nor one of the packaged recipes {recipe_names()}")


def load_config_file(spec: str | os.PathLike):
    path, _, variant = resolve_config(spec).partition(":")
    module_spec = importlib.util.spec_from_file_location(f"config_file_{Path(path).stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module.get_config(variant) if variant else module.get_config()
