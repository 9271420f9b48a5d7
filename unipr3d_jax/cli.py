"""The command lines' shared vocabulary: one option name, format and parser for each thing they all take.

    --image-size HxW    images fed to the model (config key image_size), e.g. 392x518
    --batch-size N      items per batch (config key batch_size)
    --checkpoint PATH   a model directory or a PyTorch checkpoint
    --workdir DIR       where a command keeps what it writes
    PATH, DIR           a local path or a gs://bucket/... URL (`locations`); any other scheme:// is refused
    --compile-cache DIR compiled programs kept for the next run (config key compile_cache)
"""

from __future__ import annotations

import argparse
import math


def image_size(text: str) -> tuple[int, int]:
    """'392x518' -> (392, 518), both positive."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW (height x width) such as 392x518, got {text!r}") from None
    if height < 1 or width < 1:
        raise argparse.ArgumentTypeError(f"expected a positive height and width, got {text!r}")
    return height, width


def location_argument(text: str):
    """A path option's value as a location (a local path, or a gs:// URL); argparse names the option."""
    from unipr3d_jax.locations import LocationError, location

    try:
        return location(text, "")
    except LocationError as error:
        raise argparse.ArgumentTypeError(str(error).removeprefix(": ")) from None


def exit_at_once(message: str) -> None:
    """Prints `error: message` and ends the process now with status 2, its worker processes killed first: for a
    process with a stuck thread (one that JAX's start-up or a stalled input pipeline holds), which a normal exit
    would wait for."""
    import multiprocessing
    import os
    import sys

    print(f"error: {message}", file=sys.stderr, flush=True)
    for child in multiprocessing.active_children():
        child.kill()
    os._exit(2)


def first_line(error: BaseException) -> str:
    """An exception's message cut to its first line, for one-line reports of errors from deep inside libraries."""
    return (str(error).strip().splitlines() or [type(error).__name__])[0][:300]


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite positive number, got {text!r}")
    return value


def add_image_size(parser: argparse.ArgumentParser, default: tuple[int, int], what: str = "model input") -> None:
    parser.add_argument("--image-size", type=image_size, default=default, metavar="HxW",
                        help=f"{what} height x width (default {default[0]}x{default[1]})")


def add_attention(parser: argparse.ArgumentParser) -> None:
    from unipr3d_jax.config import ATTENTION_IMPLEMENTATIONS

    parser.add_argument("--attention", choices=[k for k in ATTENTION_IMPLEMENTATIONS if k], default=None,
                        help="how attention is computed (default: the platform's, docs/accelerators.md)")


def add_compile_cache(parser: argparse.ArgumentParser) -> None:
    from unipr3d_jax.compile_cache import default_folder

    parser.add_argument("--compile-cache", default=default_folder(), metavar="DIR",
                        help="keep compiled programs here for the next run, in a folder per processor ('' for none; "
                        "default $JAX_COMPILATION_CACHE_DIR, else ~/.cache/unipr3d_jax/compiled), as train.py's and "
                        "eval.py's config.compile_cache")


def add_batch_size(parser: argparse.ArgumentParser, default: int) -> None:
    parser.add_argument("--batch-size", type=positive_int, default=default, metavar="N",
                        help=f"items per batch (default {default})")


def _with_recipe_paths(argv: list[str]) -> list[str]:
    """`--config seq5:bf16` (a packaged recipe's name) as `--config /its/path/seq5.py:bf16`."""
    from unipr3d_jax.config_files import resolve_config

    argv = list(argv)
    for i, arg in enumerate(argv):
        if arg.startswith("--config="):
            argv[i] = "--config=" + resolve_config(arg[len("--config="):])
        elif arg == "--config" and i + 1 < len(argv):
            argv[i + 1] = resolve_config(argv[i + 1])
    return argv


def parse_config_flags(argv: list[str]) -> list[str]:
    """absl's flag parsing for the commands configured by `--config file.py[:variant]` or `--config recipe[:variant]`
    and `--config.<key>=<value>`, with one error line instead of a traceback for a missing config file, an unknown
    key or a value of the wrong type. The libraries' INFO logging (JAX, Orbax, faiss) stays off unless absl's own
    `--verbosity=0` (or `-v 0`) asks for it; their warnings and errors show."""
    import sys

    from absl import flags, logging

    try:
        remaining = flags.FLAGS(_with_recipe_paths(argv))
        if not flags.FLAGS["verbosity"].present:
            logging.set_verbosity(logging.WARNING)
        return remaining
    except FileNotFoundError as error:
        print(f"error: --config: {error}", file=sys.stderr)
    except (AttributeError, KeyError) as error:  # ml_collections' way of saying "no such key"
        print(f"error: --config: no setting named {str(error).strip(chr(34))} in the config file", file=sys.stderr)
    except (flags.Error, TypeError, ValueError) as error:
        print(f"error: {_without_traceback(str(error))}", file=sys.stderr)
    sys.exit(2)


def _without_traceback(message: str) -> str:
    """ml_collections puts the traceback of an error in a config file's `get_config` (an unknown variant, say) into
    its flag error: the error's first line and the exception's own, without the lines between."""
    lines = message.strip().splitlines()
    if not any(line.startswith("Traceback (most recent call last)") for line in lines):
        return message
    return f"{lines[0].rstrip(': ')}: {lines[-1].strip()}"


def run_config_command(main, description: str, default_config: str | None = None) -> None:
    """absl's `app.run(main)` for a command configured by `--config` (training, evaluation). `--help` prints
    `description` and exits 0 (absl's short help lists none of these commands' settings, and exits 1);
    `default_config` stands in when no `--config` is given."""
    import sys

    from absl import app

    from unipr3d_jax.config_files import recipe_names

    argv = list(sys.argv)
    if any(a in ("-h", "--help") for a in argv[1:]):
        print(f"{description.strip()}\n\nRecipes shipped with the package (--config NAME[:variant]): "
              f"{', '.join(recipe_names())}. absl's own flags: --helpfull.")
        sys.exit(0)
    if default_config and not any(a == "--config" or a.startswith("--config=") for a in argv[1:]):
        argv[1:1] = [f"--config={default_config}"]  # parse_config_flags finds the recipe
    app.run(main, argv=argv, flags_parser=parse_config_flags)
