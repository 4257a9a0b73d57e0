"""The package's import graph: no cycles (function-level imports included), the layout's boundaries,
and the entry points of pyproject.toml.

Static checks on the source (ast), so they run in a second and need none of the heavy packages.
"""

import ast
import importlib
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "oig_nerfstudio"


def _modules():
    """Module name -> source path for every module of the package."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path):
    """The package modules that ``name`` imports anywhere in its source, with the line and whether the
    import is at the top level of the module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    top = {id(node) for node in tree.body}
    found = []
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        for t in targets:
            while t and t not in MODULES:  # `import a.b.c` of a name inside a module: the module
                t = t.rpartition(".")[0]
            if t.startswith("oig_nerfstudio") and t != name:
                found.append((t, node.lineno, id(node) in top))
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def test_no_import_cycles_including_function_level_imports():
    edges = {m: sorted({t for t, _, _ in deps if not MODULES[t].name == "__init__.py" or t != m})
             for m, deps in GRAPH.items()}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in edges[m]:
            if state.get(t) == "open":
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


MAX_LINES = 800
"""Files of the package stay under this many lines (one job per file)."""
BELOW_THE_COMMANDS = ("oig_nerfstudio.synthetic", "oig_nerfstudio.model", "oig_nerfstudio.data",
                      "oig_nerfstudio.preprocess")
"""Packages that never import the command-line front ends (``oig_nerfstudio.scripts``)."""


def test_files_stay_short_no_two_modules_import_each_other_and_no_low_layer_imports_the_commands():
    """Every file of the package is under MAX_LINES lines; no two modules import each other (top-level and
    function-level imports alike); the synthetic generator, the model, the data and the preprocessing never
    import ``oig_nerfstudio.scripts``."""
    long = [f"{path.relative_to(ROOT)}: {n} lines" for path in sorted(PACKAGE.rglob("*"))
            if path.is_file() and path.suffix != ".pyc" and (n := len(path.read_bytes().splitlines())) > MAX_LINES]
    edges = {m: {t for t, _, _ in deps} for m, deps in GRAPH.items()}
    mutual = sorted(f"{a} <-> {b}" for a, targets in edges.items() for b in targets if a < b and a in edges[b])
    up = [f"{m}:{line} imports {t}" for m, deps in GRAPH.items() for t, line, _ in deps
          if m.startswith(BELOW_THE_COMMANDS) and t.startswith("oig_nerfstudio.scripts")]
    assert not long, "files over the line limit: " + "; ".join(long)
    assert not mutual, "modules importing each other: " + "; ".join(mutual)
    assert not up, "imports up into the commands: " + "; ".join(up)


def test_own_light_modules_are_imported_at_the_top():
    """Function-level imports of the package's own modules only in the command-line front ends, which
    parse their arguments before importing torch."""
    late = [f"{m}:{line} imports {t}" for m, deps in GRAPH.items() for t, line, at_top in deps
            if not at_top and not m.startswith("oig_nerfstudio.scripts.")]
    assert not late, "\n".join(late)


def test_the_model_never_imports_the_synthetic_generator_or_the_commands():
    bad = [f"{m} -> {t}" for m, deps in GRAPH.items() for t, _, _ in deps
           if not m.startswith(("oig_nerfstudio.synthetic", "oig_nerfstudio.scripts"))
           and t.startswith(("oig_nerfstudio.synthetic", "oig_nerfstudio.scripts"))]
    assert not bad, bad


@pytest.mark.parametrize("old", [
    "oig_nerfstudio.data.synthetic", "oig_nerfstudio.data.sharded_preprocess", "oig_nerfstudio.eval.synthetic_gt",
    "oig_nerfstudio.data.clip_features", "oig_nerfstudio.data.feature_cache",
])
def test_moved_modules_are_gone(old):
    assert old not in MODULES


@pytest.mark.parametrize("old,name", [("oig_nerfstudio.data.preprocess", "PreprocessConfig"),
                                      ("oig_nerfstudio.data.sam_masks", "SamMaskConfig")])
def test_config_classes_keep_their_old_paths_for_saved_configs(old, name):
    """A config.yml written before the move names these classes by their old module: it still loads, and
    the old module holds nothing else."""
    import yaml

    module = importlib.import_module(old)
    assert [n for n in vars(module) if not n.startswith("__")] == [name]
    loaded = yaml.load(f"!!python/object:{old}.{name} {{}}\n", Loader=yaml.Loader)
    assert type(loaded).__name__ == name and type(loaded).__module__.startswith("oig_nerfstudio.preprocess.")


def test_entry_points_resolve():
    """Every command and method config named in pyproject.toml imports and exists."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    targets = list(meta["scripts"].values()) + list(meta["entry-points"]["nerfstudio.method_configs"].values())
    for target in targets:
        module, attr = target.split(":")
        assert hasattr(importlib.import_module(module), attr), target
