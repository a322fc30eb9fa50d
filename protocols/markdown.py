"""Markdown tables, as the command-line tools (``python -m protocols.probe``) and the reports
(``reports``, which may import this package) print them and ``docs/fidelity.md`` quotes them."""

from __future__ import annotations

from collections.abc import Iterable

import pandas as pd

__all__ = ["frame", "table"]


def _line(cells: Iterable[object]) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def table(head: Iterable[object], rows: Iterable[Iterable[object]],
          align: Iterable[str] | None = None) -> str:  # fmt: skip
    """A Markdown table: the header cells ``head``, the alignment row ``align`` (default ``---``
    under every header cell), then one line per row of ``rows`` (each cell as ``str`` gives it)."""
    head = list(head)
    lines = [_line(head), _line(["---"] * len(head) if align is None else align)]
    lines += [_line(row) for row in rows]
    return "\n".join(lines)


def frame(data: pd.DataFrame) -> str:
    """A frame as a Markdown table: its columns as the header, its rows (no index) below."""
    return table(data.columns, data.itertuples(index=False))
