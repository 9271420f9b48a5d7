"""Config files as `train.py --config` and `eval.py --config` read them: `path/to/file.py[:variant]`, a module with
`get_config(variant)` (or `get_config()` when no variant is given)."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path


def load_config_file(spec: str | os.PathLike):
    path, _, variant = str(spec).partition(":")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such config file")
    module_spec = importlib.util.spec_from_file_location(f"config_file_{path.stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module.get_config(variant) if variant else module.get_config()
