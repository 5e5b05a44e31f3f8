"""Strip outputs, execution counts and run metadata from Jupyter notebooks, in place.

    python notebooks/strip_outputs.py              # every *.ipynb in notebooks/
    python notebooks/strip_outputs.py a.ipynb ...  # the named notebooks
    python notebooks/strip_outputs.py --check      # change nothing; exit 1 naming the ones that need it

Notebooks are stored in git without outputs (tests/test_notebooks.py checks). Only what a run
adds is removed: code-cell outputs and execution counts, the per-cell run metadata (``execution``,
``ExecuteTime``, ``collapsed``, ``scrolled``) and the notebook's ``widgets`` / ``signature``
metadata. Files are written as Jupyter writes them (JSON, indent 1, sorted keys), and only when
something changed. Standard library only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

CELL_METADATA = ("execution", "ExecuteTime", "collapsed", "scrolled")
NOTEBOOK_METADATA = ("widgets", "signature")


def strip(nb: dict) -> bool:
    """Strip ``nb`` (a notebook as parsed JSON) in place; True when anything was removed."""
    changed = False
    for key in NOTEBOOK_METADATA:
        changed |= nb.get("metadata", {}).pop(key, None) is not None
    for cell in nb.get("cells", []):
        meta = cell.get("metadata", {})
        for key in CELL_METADATA:
            changed |= meta.pop(key, None) is not None
        if cell.get("cell_type") == "code":
            if cell.get("outputs") != [] or cell.get("execution_count") is not None:
                changed = True
            cell["outputs"] = []
            cell["execution_count"] = None
    return changed


def dumps(nb: dict) -> str:
    """The notebook as Jupyter / nbformat write it."""
    return json.dumps(nb, indent=1, sort_keys=True, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("notebooks", nargs="*", type=Path, help="notebooks (default: every *.ipynb next to this script)")
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if any notebook needs stripping")
    args = ap.parse_args(argv)
    paths = args.notebooks or sorted(Path(__file__).resolve().parent.glob("*.ipynb"))
    dirty = []
    for path in paths:
        try:
            nb = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            print(f"{path}: cannot read as a notebook ({e})", file=sys.stderr)
            return 2
        if strip(nb):
            dirty.append(path)
            if not args.check:
                path.write_text(dumps(nb), encoding="utf-8")
    verb = "needs stripping" if args.check else "stripped"
    for path in dirty:
        print(f"{path}: {verb}")
    return 1 if args.check and dirty else 0


if __name__ == "__main__":
    raise SystemExit(main())
