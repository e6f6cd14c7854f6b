"""brakebench.jit: one kernel source, run compiled and interpreted, cache keyed by sources."""

from __future__ import annotations

import sys
import textwrap
import uuid

import pytest

from brakebench import jit


@pytest.fixture
def kernels(tmp_path, monkeypatch):
    """A throwaway package of two kernel modules, the second calling the first via link."""
    pkg = "kp" + uuid.uuid4().hex[:8]
    root = tmp_path / pkg
    root.mkdir()
    (root / "__init__.py").write_text("")
    (root / "a.py").write_text(textwrap.dedent("""
        import math
        from brakebench.jit import kernel

        @kernel
        def f(x):
            return math.sqrt(x * x + 1.0)
    """))
    (root / "b.py").write_text(textwrap.dedent(f"""
        from brakebench import jit
        from brakebench.jit import kernel

        a = jit.link("{pkg}.a", globals())

        @kernel
        def g(x):
            return a.f(x) * 2.0
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield pkg
    for name in [m for m in sys.modules if m.startswith(pkg)]:
        del sys.modules[name]


def test_the_interpreted_twin_runs_the_same_source_without_the_jit(kernels):
    b = jit.compiled(f"{kernels}.b")
    ib = jit.interpreted(f"{kernels}.b")
    assert ib is not b and ib is jit.interpreted(b)
    assert not hasattr(ib.g, "py_func")  # a plain function ...
    assert ib.a is jit.interpreted(f"{kernels}.a")  # ... whose callee is interpreted too
    assert ib.g(3.0) == 2.0 * (10.0 ** 0.5)
    if jit.available():
        assert hasattr(b.g, "py_func") and b.a is jit.compiled(f"{kernels}.a")
        assert b.g(3.0) == ib.g(3.0)


def test_engine_names_are_checked(kernels):
    assert jit.engine(f"{kernels}.a", "python") is jit.interpreted(f"{kernels}.a")
    with pytest.raises(ValueError, match="engine must be"):
        jit.engine(f"{kernels}.a", "fast")


def test_the_cache_is_keyed_by_the_kernel_sources(kernels, monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "c"))
    monkeypatch.setattr(jit, "KERNEL_MODULES", (f"{kernels}.a", f"{kernels}.b"))
    before = jit.cache_dir()
    assert before.parent == tmp_path / "c" and before.is_dir()
    src = tmp_path / kernels / "a.py"
    src.write_text(src.read_text() + "\n# an edit of the callee only\n")
    after = jit.cache_dir()
    assert after != before  # the caller's cache entries cannot outlive its callee's edit
    assert jit.prune_cache() == [before] and not before.exists()
