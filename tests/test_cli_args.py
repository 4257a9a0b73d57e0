"""Tests of oig_nerfstudio.cli_args: repeatable list options, and the commands' early checks.

The early checks run every command (oig-query, oig-export, oig-ablate, oig-demo) in a subprocess with
``-X importtime``: a bad path must fail with a message naming it, before torch or nerfstudio is imported.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest

from oig_nerfstudio.scripts.ablate import AblateCommand
from oig_nerfstudio.cli_args import (
    CommandError,
    list_flags,
    merge_repeated_flags,
    parse,
    require_file,
    require_writable_file,
    require_writable_folder,
)
from oig_nerfstudio.scripts.export import ExportCommand
from oig_nerfstudio.scripts.query import QueryCommand

ROOT = Path(__file__).resolve().parents[1]


def test_repeated_flags_add_up_and_the_space_separated_form_still_works():
    both = ["--load-config", "c.yml", "--text", "red ball", "--top", "2", "--text", "blue box"]
    assert parse(QueryCommand, both).text == ["red ball", "blue box"]
    assert parse(QueryCommand, both).top == 2
    assert parse(QueryCommand, ["--load-config", "c.yml", "--text", "a", "b", "--text=c"]).text == ["a", "b", "c"]
    q = parse(QueryCommand, ["--load-config", "c.yml", "--text", "a", "--negative", "x", "--negative", "y"])
    assert q.text == ["a"] and q.negative == ["x", "y"]
    e = parse(ExportCommand, ["--load-config", "c.yml", "--label-text", "chair", "--label_text", "table"])
    assert e.label_text == ["chair", "table"]
    a = parse(AblateCommand, ["--load-config", "c.yml", "--alphas", "0.1", "--alphas", "-0.5", "--aggregations", "mean"])
    assert a.alphas == (0.1, -0.5)  # replaces the default, as a single occurrence does
    assert a.aggregations == ("mean",)
    assert parse(AblateCommand, ["--load-config", "c.yml"]).alphas == AblateCommand.alphas


def test_merge_keeps_other_arguments_in_order():
    args = ["--x", "a", "--y", "1", "--x", "b", "c", "--flag", "--x=d", "--", "--x", "e"]
    assert merge_repeated_flags(args, {"--x"}) == ["--x", "a", "b", "c", "d", "--y", "1", "--flag", "--", "--x", "e"]
    assert list_flags(QueryCommand) == {"--text", "--negative"}
    assert list_flags(AblateCommand) == {"--alphas", "--aggregations"}


def test_every_command_with_a_list_option_parses_with_repeatable_flags():
    """A command module whose config has a list/tuple field must parse with cli_args.parse (tyro.cli
    alone keeps only the last occurrence of a repeated flag)."""
    modules = [f"oig_nerfstudio.scripts.{p.stem}" for p in sorted((ROOT / "oig_nerfstudio" / "scripts").glob("*.py"))
               if p.stem != "__init__"] + ["oig_nerfstudio.synthetic.scene"]
    checked = []
    for name in modules:
        module = importlib.import_module(name)
        if not hasattr(module, "main"):
            continue
        for call in ast.walk(ast.parse(inspect.getsource(module.main))):
            func = getattr(call, "func", None)
            called = func.id if isinstance(func, ast.Name) else getattr(func, "attr", "")
            if called not in ("cli", "parse") or not call.args or not isinstance(call.args[0], ast.Name):
                continue
            command = getattr(module, call.args[0].id)
            if list_flags(command):
                assert called == "parse", f"{name}.main parses {command.__name__}, which has list options, with tyro.cli"
                checked.append(name)
    assert {"oig_nerfstudio.scripts.query", "oig_nerfstudio.scripts.export", "oig_nerfstudio.scripts.ablate"} <= set(checked)


def test_path_checks(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    with pytest.raises(CommandError, match="does not exist"):
        require_file(tmp_path / "missing.yml", "--load-config", "a config")
    with pytest.raises(CommandError, match="is a folder"):
        require_file(tmp_path, "--load-config", "a config")
    require_file(a_file, "--load-config", "a config")
    with pytest.raises(CommandError, match=f"{a_file} is a file, not a folder"):
        require_writable_file(a_file / "out.ply", "--output")
    with pytest.raises(CommandError, match="is a folder"):
        require_writable_file(tmp_path, "--output")
    require_writable_file(tmp_path / "new" / "deeper" / "out.ply", "--output")  # folders are created
    with pytest.raises(CommandError, match="is a file"):
        require_writable_folder(a_file, "--output")
    with pytest.raises(CommandError, match=f"{a_file} is a file, not a folder"):
        require_writable_folder(a_file / "sub", "--output")
    require_writable_folder(tmp_path / "new", "--output")
    assert str(CommandError("x").code) == "error: x"


def _run_early(module: str, args, tmp_path):
    """Run a command's main in a fresh interpreter; (exit status, its message, modules it imported)."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", f"from oig_nerfstudio.scripts.{module} import main; main()",
         *map(str, args)], capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    imported = {m.group(1).strip() for m in re.finditer(r"^import time:.*\|\s*(\S+)\s*$", proc.stderr, re.M)}
    message = "\n".join(line for line in proc.stderr.splitlines() if not line.startswith("import time:"))
    return proc.returncode, message, imported


def _cases(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    config = tmp_path / "config.yml"
    config.write_text("stand-in: the checks run before it is read\n")
    missing = tmp_path / "outputs" / "nothing" / "config.yml"
    unwritable = a_file / "out.ply"  # under a regular file: unwritable even for root
    return [
        ("query", ["--load-config", missing, "--text", "chair"], str(missing)),
        ("query", ["--load-config", config], "at least one --text"),
        ("query", ["--load-config", config, "--text", "a", "--text", "b", "--ply-out", unwritable],
         f"{a_file} is a file, not a folder"),
        ("query", ["--load-config", config, "--text", "a", "--text-embeddings", tmp_path / "t.json"], "t.json does not exist"),
        ("export", ["--load-config", missing], str(missing)),
        ("export", ["--load-config", config, "--output", unwritable], f"cannot write --output {unwritable}"),
        ("export", ["--load-config", config, "--output", tmp_path], "is a folder"),
        ("ablate", ["--load-config", missing], str(missing)),
        ("ablate", ["--load-config", config, "--output", a_file / "ablation"], "is a file, not a folder"),
        ("ablate", ["--load-config", config, "--alphas", "0.5", "--alphas", "2"], "--alphas 2.0"),
        ("ablate", ["--load-config", config, "--aggregations", "max"], "unknown; choose from mean, attention"),
        ("demo", ["--output", a_file / "demo"], f"{a_file} is a file, not a folder"),
        ("demo", ["--output", a_file], "is a file: give a folder"),
    ]


def test_commands_refuse_bad_paths_before_importing_torch(tmp_path):
    for module, args, needle in _cases(tmp_path):
        code, message, imported = _run_early(module, args, tmp_path)
        assert code != 0, (module, args)
        assert needle in message, (module, args, message[-2000:])
        assert "oig_nerfstudio.cli_args" in imported  # importtime saw the run
        heavy = sorted(imported & {"torch", "nerfstudio", "numpy"})
        assert not heavy, (module, args, heavy)
