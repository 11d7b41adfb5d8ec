"""Package-level checks: the stubs list exactly the native functions with their signatures,
submodules import, the layout documents match the tree."""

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


def _stub_params(fn: ast.FunctionDef, method: bool) -> list[tuple[str, str]]:
    a = fn.args
    out = [(x.arg, "POSITIONAL_ONLY") for x in a.posonlyargs]
    out += [(x.arg, "POSITIONAL_OR_KEYWORD") for x in a.args]
    out += [(a.vararg.arg, "VAR_POSITIONAL")] if a.vararg else []
    out += [(x.arg, "KEYWORD_ONLY") for x in a.kwonlyargs]
    out += [(a.kwarg.arg, "VAR_KEYWORD")] if a.kwarg else []
    return out[1:] if method and out and out[0][0] in ("self", "cls") else out


def _runtime_params(obj: object, method: bool) -> list[tuple[str, str]]:
    import inspect

    out = [(p.name, p.kind.name) for p in inspect.signature(obj).parameters.values()]
    return out[1:] if method and out and out[0][0] in ("self", "$self", "cls") else out


def test_stub_signatures_match_the_native_module():
    """Issue 17: parameter names and kinds (positional-only, keyword-only, ...) of every stubbed
    function, constructor and method against the signatures pyo3 gives the native module (the
    part of ``mypy.stubtest`` that pyo3's text signatures support: their defaults read ``...``)."""
    tree = ast.parse(Path(pmrs.__file__).with_name("_core.pyi").read_text())
    bad = []
    checked = 0
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            want, got = _stub_params(node, False), _runtime_params(getattr(core, node.name), False)
            checked += 1
            if want != got:
                bad.append((node.name, want, got))
        elif isinstance(node, ast.ClassDef):
            cls = getattr(core, node.name)
            for m in node.body:
                if not isinstance(m, ast.FunctionDef) or any(
                        isinstance(d, ast.Name) and d.id == "property" for d in m.decorator_list):
                    continue
                if m.name == "__init__":
                    got = _runtime_params(cls, False)  # pyo3's #[new]
                else:
                    attr = cls.__dict__.get(m.name)
                    assert attr is not None, f"{node.name}.{m.name}: stubbed, not at runtime"
                    try:
                        got = _runtime_params(attr, True)
                    except (TypeError, ValueError):  # a slot wrapper without a text signature
                        continue
                want = _stub_params(m, True)
                checked += 1
                if want != got:
                    bad.append((f"{node.name}.{m.name}", want, got))
    assert checked > 80  # 83 when written
    assert bad == []


def test_submodules_are_exposed():
    for name in ("camera", "data", "sampling", "se3", "metrics", "rvs", "retrieval", "synthetic",
                 "errors"):
        assert hasattr(pmrs, name), name
    assert pmrs.camera.Intrinsics is core.Intrinsics


ROOT = Path(__file__).resolve().parents[1]


def test_the_module_map_lists_every_source_file_and_nothing_else():
    """ARCHITECTURE.md's module map names each source file once; a file added, moved or
    removed without the map fails here."""
    text = (ROOT / "ARCHITECTURE.md").read_text(encoding="utf-8")
    import re

    listed = re.findall(r"^- `([^`]+)`:", text, flags=re.M)
    assert len(listed) == len(set(listed)), "a file listed twice"
    tree = {str(p.relative_to(ROOT)) for pat in ("crates/*/src/**/*.rs", "crates/*/benches/*.rs",
                                                  "python/pmrs/**/*.py", "benchmarks/*.py")
            for p in ROOT.glob(pat)}
    assert sorted(set(listed) - tree) == [], "listed but not in the tree"
    assert sorted(tree - set(listed)) == [], "in the tree but not in ARCHITECTURE.md"


def test_the_readme_layout_table_names_existing_folders_and_every_crate():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    import re

    section = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    paths = re.findall(r"^\| `([^`]+)` \|", section, flags=re.M)
    for p in paths:
        assert (ROOT / p).exists(), p
    crates = {f"crates/{p.name}" for p in (ROOT / "crates").iterdir()
              if (p / "Cargo.toml").is_file()}
    assert crates <= set(paths), sorted(crates - set(paths))


def test_plain_cargo_finds_the_venvs_torch_whatever_its_python_version():
    """Issue 17: `.cargo/config.toml` pinned `.venv/lib/python3.11/...`, so plain `cargo`
    failed with any other Python. It now names `.venv/libtorch`, a link `make` creates."""
    import tomllib

    cfg = tomllib.loads((ROOT / ".cargo" / "config.toml").read_text(encoding="utf-8"))
    value = cfg["env"]["LIBTORCH"]["value"]
    assert "python3" not in value and cfg["env"]["LIBTORCH"]["relative"] is True
    link = ROOT / value
    import sys

    if Path(sys.prefix).resolve() != (ROOT / ".venv").resolve():
        import pytest

        pytest.skip("not running in the default .venv (VENV=...): its link is elsewhere")
    assert (link / "lib").is_dir(), f"{link} (made by make) does not lead to torch's lib folder"
    import torch

    assert link.resolve() == Path(torch.__file__).resolve().parent


def test_apr_checkpoint_schema_has_one_reader():
    """The APR checkpoint state is read by Rust (pm_apr::checkpoint) for pm-eval, the trainer's
    check and Localizer alike: no Python module hard-codes the format string."""
    import json

    import pytest

    assert core.apr_checkpoint_format() == "pmrs-apr-1"
    for f in Path(pmrs.__file__).parent.rglob("*.py"):
        assert '"pmrs-apr-1"' not in f.read_text(encoding="utf-8"), f
    state = {"format": "pmrs-apr-1", "apr": {"feature_dim": 8, "feature_stride": 4},
             "world": {"average_c2w": [[1.0 if i == j else 0.0 for j in range(4)]
                                       for i in range(4)], "scale": 1.0},
             "image_size": [40, 32], "extra": {"kept": True}}
    net = core.apr_checkpoint_state(json.dumps(state), "checkpoint x", 4)
    # backbone: the schema's default for old checkpoints
    assert net == {"feature_dim": 8, "feature_stride": 4, "adapt_hidden": 4,
                   "backbone": "vgg16"}
    state["format"] = "pmrs-checkpoint-1"
    with pytest.raises(pmrs.CheckpointError, match="^checkpoint x is not an APR checkpoint"):
        core.apr_checkpoint_state(json.dumps(state), "checkpoint x")
    with pytest.raises(pmrs.CheckpointError, match="^checkpoint x: its state is not JSON"):
        core.apr_checkpoint_state("{", "checkpoint x")
