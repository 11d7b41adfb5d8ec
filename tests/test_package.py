"""Package-level checks: the stubs list exactly the native functions, submodules import."""

from __future__ import annotations

import ast
from pathlib import Path

import pmrs
import pmrs._core as core


def test_stubs_match_the_native_module():
    stub_file = Path(pmrs.__file__).with_name("_core.pyi")
    tree = ast.parse(stub_file.read_text())
    stubbed = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    native = {n for n in dir(core) if not n.startswith("__") and callable(getattr(core, n))}
    assert stubbed == native
    assert Path(pmrs.__file__).with_name("py.typed").exists()


def test_submodules_are_exposed():
    for name in ("camera", "data", "sampling", "se3", "metrics", "rvs", "retrieval", "synthetic",
                 "errors"):
        assert hasattr(pmrs, name), name
    assert pmrs.camera.Intrinsics is core.Intrinsics
