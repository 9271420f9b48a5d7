"""The users' compilation cache: a folder per processor, '' for none, a bad setting named."""

import jax
import pytest
from jax.experimental.compilation_cache import compilation_cache

from unipr3d_jax import compile_cache


@pytest.fixture
def jax_cache_settings():
    """The test process's own cache settings, put back afterwards."""
    kept = jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir
    yield
    jax.config.update("jax_enable_compilation_cache", kept[0])
    jax.config.update("jax_compilation_cache_dir", kept[1])
    compilation_cache.reset_cache()


def test_a_folder_per_processor_and_none_for_an_empty_setting(tmp_path, jax_cache_settings):
    used = compile_cache.enable(str(tmp_path / "compiled"), "config.compile_cache")
    assert used == tmp_path / "compiled" / compile_cache.processor_key() and used.is_dir()
    assert jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir == str(used)
    assert compile_cache.enable("", "config.compile_cache") is None and not jax.config.jax_enable_compilation_cache
    with pytest.raises(ValueError, match="config.compile_cache: expected a folder, or '' for no cache, got 3"):
        compile_cache.enable(3, "config.compile_cache")
    (tmp_path / "file").write_text("")
    with pytest.raises(OSError, match=r"config.compile_cache: cannot create the compilation cache .*file"):
        compile_cache.enable(str(tmp_path / "file"), "config.compile_cache")


def test_jax_s_own_variable_is_the_default(monkeypatch):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/some/where")
    assert compile_cache.default_folder() == "/some/where"
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    assert compile_cache.default_folder() == "~/.cache/unipr3d_jax/compiled"
