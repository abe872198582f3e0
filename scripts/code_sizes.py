"""The largest modules and functions of some packages, against the size limits of the style guide.

    python scripts/code_sizes.py dcmm/server            # the 5 largest of each, limits 400 / 80 lines
    python scripts/code_sizes.py dcmm/server dcmm/search --top 10

Exits 1 when a module is over ``--module-lines`` or a function (a method, a nested function) is
over ``--function-lines``; a function's size counts its decorators, signature, docstring and body.
"""
from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


def functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, lines) of every function in ``tree``, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            start = min([node.lineno] + [d.lineno for d in node.decorator_list])
            yield f"{prefix}{node.name}", node.end_lineno - start + 1
            yield from functions(node, f"{prefix}{node.name}.")
        elif isinstance(node, ast.ClassDef):
            yield from functions(node, f"{prefix}{node.name}.")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", help="packages (folders) or modules to measure")
    ap.add_argument("--module-lines", type=int, default=400, help="most lines a module may have")
    ap.add_argument("--function-lines", type=int, default=80, help="most lines a function may have")
    ap.add_argument("--top", type=int, default=5, help="how many of the largest to list")
    a = ap.parse_args(argv)
    files = sorted({f for p in map(Path, a.paths) for f in ([p] if p.is_file() else p.rglob("*.py"))})
    mods = [(str(f), len(f.read_text().splitlines())) for f in files]
    funcs = [(f"{f}:{name}", n) for f in files for name, n in functions(ast.parse(f.read_text(), str(f)))]
    over = 0
    for title, rows, limit in (("modules", mods, a.module_lines), ("functions", funcs, a.function_lines)):
        print(f"largest {title} (limit {limit} lines)")
        for name, n in sorted(rows, key=lambda r: -r[1])[:a.top]:
            print(f"  {n:5d}  {name}{'  OVER' if n > limit else ''}")
        over += sum(n > limit for _, n in rows)
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
