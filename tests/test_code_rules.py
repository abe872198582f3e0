"""Rules of the code base that a reader should be able to rely on, checked on the source."""
from __future__ import annotations

import ast
from pathlib import Path

import dcmm

PACKAGE = Path(dcmm.__file__).parent


def _config_defaults(tree: ast.AST) -> list[tuple[str, int]]:
    """(function, line) of each parameter whose default builds a ``...Config()`` instance."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for d in [*node.args.defaults, *filter(None, node.args.kw_defaults)]:
                f = d.func if isinstance(d, ast.Call) else None
                name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
                if name.endswith("Config"):
                    found.append((node.name, d.lineno))
    return found


def test_the_rule_finds_a_config_instance_default():
    tree = ast.parse("def f(a, cfg: XConfig = XConfig(), *, b=m.YConfig()):\n    pass\ndef g(cfg=None):\n    pass\n")
    assert _config_defaults(tree) == [("f", 1), ("f", 1)]


def test_no_function_shares_one_mutable_config_instance_as_its_default():
    """A dataclass default is built once and shared by every call: a caller that mutates it changes
    the default of every later call. Defaults are None and the config is built inside."""
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        bad += [f"{rel}:{line} {fn}" for fn, line in _config_defaults(ast.parse(path.read_text()))]
    assert not bad, bad


def test_modules_and_functions_stay_readable_sizes():
    """No module of the package over 450 lines, no function over 80 (docs/ARCHITECTURE.md's layout;
    ``scripts/code_sizes.py dcmm`` lists the largest)."""
    import subprocess
    import sys

    script = PACKAGE.parent / "scripts" / "code_sizes.py"
    r = subprocess.run([sys.executable, str(script), str(PACKAGE), "--module-lines", "450", "--function-lines", "80"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout
