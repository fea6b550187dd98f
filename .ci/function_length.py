"""Fail when a function of the library is longer than the project's bound (80 lines).

ruff bounds complexity (C901) and statements per function, not lines; this
check adds the line bound the code review agreed on. A function's length is
counted from its ``def`` line to its last line, docstring included.
Usage: python .ci/function_length.py [--max N] PATH...
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


def long_functions(path: Path, limit: int) -> list[str]:
    """``path:line: name is N lines`` for every function in ``path`` longer than ``limit``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            length = (node.end_lineno or node.lineno) - first + 1
            if length > limit:
                found.append(f"{path}:{node.lineno}: {node.name} is {length} lines (at most {limit})")
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max", type=int, default=80)
    parser.add_argument("paths", nargs="+", type=Path)
    args = parser.parse_args()
    files = [p for root in args.paths for p in ([root] if root.is_file() else sorted(root.rglob("*.py")))]
    found = [line for f in files for line in long_functions(f, args.max)]
    print("\n".join(found) if found else f"{len(files)} files: no function over {args.max} lines")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
