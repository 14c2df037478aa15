"""The first run: the kernel cache is filled by the install, and a compile is announced."""

from __future__ import annotations

import os

from conftest import run_magstep

from services.navigation import kernel_cache


def test_a_cold_cache_is_announced_before_compiling(tmp_path, monkeypatch):
    source = tmp_path / "kernel.py"
    source.write_text("# stand-in source\n")
    monkeypatch.setattr(kernel_cache.kernel, "__file__", str(source))
    assert not kernel_cache.kernel_cached()
    said = []
    monkeypatch.setattr(kernel_cache, "Navigator", lambda params: _Nothing())
    kernel_cache.warm_up(said.append)
    assert said == [kernel_cache.COMPILE_NOTICE]
    cache = tmp_path / "__pycache__"
    cache.mkdir(exist_ok=True)
    (cache / "kernel.process-1.py311.nbi").write_text("")
    os.utime(source, (1, 1))
    assert kernel_cache.kernel_cached()
    said.clear()
    kernel_cache.warm_up(said.append)
    assert said == []


class _Nothing:
    def push_rows(self, *args):
        return None

    def predict_row(self):
        return None

    def finish_rows(self):
        return None


def test_the_install_leaves_a_warm_kernel():
    assert kernel_cache.kernel_cached(), "bootstrap.py install did not fill the kernel cache"
    result = run_magstep("navigate", "--help")
    assert result.returncode == 0


def test_a_kernel_cache_filled_from_other_sources_is_dropped(tmp_path, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    for name in kernel_cache.JIT_MODULES:
        (tmp_path / f"{name}.py").write_text(f"# {name}\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    cached = [cache / f"{name}.process-1.py311.{ext}" for name in ("kernel", "causal")
              for ext in ("nbi", "nbc")]  # fmt: skip
    other = cache / "other.process-1.py311.nbi"
    for path in [*cached, other]:
        path.write_text("")
    monkeypatch.setattr(kernel_cache.kernel, "__file__", str(tmp_path / "kernel.py"))
    assert kernel_cache.drop_stale_cache() == 4
    assert not any(path.exists() for path in cached) and other.exists()
    for path in cached:
        path.write_text("")
    assert kernel_cache.drop_stale_cache() == 0
    assert all(path.exists() for path in cached)
    (tmp_path / "strapdown.py").write_text("# strapdown, changed\n")
    assert kernel_cache.drop_stale_cache() == 4
    assert not any(path.exists() for path in cached)


def test_the_kernel_cache_under_numba_cache_dir_mirrors_the_source_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    source = tmp_path / "src" / "kernel.py"
    folder = kernel_cache.cache_folder(source)
    assert folder == tmp_path / "numba" / source.parent.resolve().relative_to("/")
