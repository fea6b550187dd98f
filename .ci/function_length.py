"""Fail when a function of the library is longer than the project's bound (80 lines).

ruff bounds complexity (C901) and statements per function, not lines; this
check adds the line bound the code review agreed on. A function's length is
counted from its ``def`` line to its last line, docstring included.
Usage: python .ci/function_length.py [--max N] PATH...

A function may stay longer only with a measured reason, listed in ALLOWED.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


#: ``path:function`` -> why it stays longer than the bound.
ALLOWED = {
    "fusion_data/synth/shader.py:shade": "one numba kernel per pixel; split into inlined helpers it gave the same "
    "bytes but shaded 15-45 % slower (best of 8 runs per case)",
}


def long_functions(path: Path, limit: int) -> list[str]:
    """``path:line: name is N lines`` for every function in ``path`` longer than ``limit``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            length = (node.end_lineno or node.lineno) - first + 1
            if length > limit and f"{path.as_posix()}:{node.name}" not in ALLOWED:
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
