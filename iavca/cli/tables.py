"""The text tables the commands print: one layout, one set of column names (their meaning is
:data:`iavca.cli.help.COLUMN_LEGEND`)."""

from __future__ import annotations

#: The columns every quality table ends with (a pose, a frame or a batch case).
SHARED_COLUMNS = (
    "min alt mm",
    "soft vol %",
    "rigidity mm",
    "soft in bone",
    "skin in body",
    "skin x",
    "skin fix mm",
    "bulge mm",
    "follow deg",
    "s",
)
#: ``iavca repose``: one row per pose or frame.
POSE_COLUMNS = ("pose/frame", "inverted", "repaired_from", "SJ<0.2 %", "SJ p1", "min dihedral", *SHARED_COLUMNS)
#: ``iavca batch``: one row per case (its worst figures).
CASE_COLUMNS = ("case", "inverted", "SJ<0.2 %", "min SJ", *SHARED_COLUMNS, "error")


def format_table(rows: list[list[str]], head: tuple[str, ...] | list[str] = POSE_COLUMNS) -> str:
    """Right-aligned text columns under ``head``."""
    widths = [max(len(r[k]) for r in [list(head), *rows]) for k in range(len(head))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in [list(head), *rows])
