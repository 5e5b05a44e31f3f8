"""Printing a benchmark's table: aligned text, or markdown with ``--markdown``."""

from __future__ import annotations

from collections.abc import Sequence


def print_table(head: Sequence[str], rows: Sequence[Sequence[str]], *, markdown: bool = False) -> None:
    """Print ``rows`` of already formatted cells under ``head``: right-aligned text (a dashed rule
    under the head) or a markdown table."""
    if markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---:|" * len(head))
        for cells in rows:
            print("| " + " | ".join(cells) + " |")
        return
    w = [max(len(h), *(len(x[k]) for x in rows)) for k, h in enumerate(head)]
    for cells in [head, ["-" * n for n in w], *rows]:
        print("  ".join(x.rjust(w[k]) for k, x in enumerate(cells)))
