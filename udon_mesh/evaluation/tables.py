"""Tables of plain data: reconstruction metrics (like the paper's Table I) and per-edge communication counters.

A metrics table always names the evaluation protocol that scored it (a line under it, the caption in a
terminal): scores of different protocols are not comparable.

Every table is built once as rows of :class:`Cell` and then written either as GitHub markdown (aligned, so it
also reads in a plain text viewer) or as a ``rich`` table for terminals.

A metric value is one of: a float, ``None`` (an empty mesh has no Artifacts/Holes, printed "—"), a
``(mean, std)`` pair (printed "4.40 ± 3.27") or a :class:`MeanStd` from :func:`mean_std` (which also says how
many runs had no value). The best value of each column is bold: lowest Artifacts and Holes, highest Completion
ratio, compared as printed (two decimals), so ties are all bold.

An edge is a dict with keys ``src``, ``dst``, ``policy`` (text, e.g. ``"up p=0.05 unlimited 0ms"``),
``offered``, ``delivered``, ``dropped`` (lost to the loss draw or a link down), ``replaced`` (replaced by a newer
map before the link took them: udon_mesh/exchange/carried.py), ``rejected`` (message counts), ``bytes`` (bytes
delivered) and ``last_contact_s`` (seconds since the last delivered message; ``None`` = never). Missing counters
print "—".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from rich.table import Table
from rich.text import Text

from udon_mesh.evaluation.protocols import protocol_caption

MISSING = "—"
DECIMALS = 2  # metric values are printed and compared with two decimals, as in the paper's tables


@dataclass(frozen=True)
class Column:
    """How one metric is headed and which direction is better."""

    header: str  # column header, with the paper's arrow
    lower_is_better: bool  # True: the lowest value is bold


METRIC_COLUMNS = {
    "artifacts_cm": Column("Artifacts (cm) ↓", lower_is_better=True),
    "holes_cm": Column("Holes (cm) ↓", lower_is_better=True),
    "completion_ratio": Column("Completion ratio (%) ↑", lower_is_better=False),
}
METRIC_KEYS = tuple(METRIC_COLUMNS)
EDGE_COLUMNS = (  # (dict key, header)
    ("src", "src"),
    ("dst", "dst"),
    ("policy", "policy"),
    ("offered", "offered"),
    ("delivered", "delivered"),
    ("dropped", "dropped"),
    ("replaced", "replaced"),
    ("rejected", "rejected"),
    ("bytes", "bytes"),
    ("last_contact_s", "last contact"),
)


class MeanStd(NamedTuple):
    """Mean and (population, ``ddof=0``) standard deviation of the values that were not None."""

    mean: float | None  # None when every value was None
    std: float | None
    n: int  # values used
    n_none: int  # values that were None or missing (e.g. empty meshes)


class Cell(NamedTuple):
    """One table cell: text, whether it is the best of its column, and a suffix printed after it (not bold)."""

    text: str
    bold: bool = False
    suffix: str = ""


def column(key: str) -> Column:
    """The :class:`Column` of metric ``key`` (ValueError naming the known keys otherwise)."""
    if key not in METRIC_COLUMNS:
        raise ValueError(f"unknown metric {key!r}; use one of {', '.join(METRIC_KEYS)}")
    return METRIC_COLUMNS[key]


def mean_std(rows: Sequence[Mapping[str, Any]], keys: Sequence[str] = METRIC_KEYS) -> dict[str, MeanStd]:
    """Per key, mean and std over ``rows`` (e.g. one metrics dict per seed), ignoring None and missing values."""
    out = {}
    for key in keys:
        values = [float(r[key]) for r in rows if r.get(key) is not None]
        n_none = len(rows) - len(values)
        if not values:
            out[key] = MeanStd(None, None, 0, n_none)
            continue
        mean = math.fsum(values) / len(values)
        std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / len(values))
        out[key] = MeanStd(mean, std, len(values), n_none)
    return out


def _center(value: Any) -> float | None:
    """The number a metric value is ranked by (its mean), or None."""
    if isinstance(value, MeanStd):
        return value.mean
    if isinstance(value, (tuple, list)):
        return None if value[0] is None else float(value[0])
    return None if value is None else float(value)


def _metric_cell(value: Any, bold: bool) -> Cell:
    if isinstance(value, MeanStd):
        suffix = f" ({value.n_none}/{value.n + value.n_none} missing)" if value.n_none else ""
        if value.mean is None:
            return Cell(MISSING, suffix=suffix)
        return Cell(f"{value.mean:.{DECIMALS}f} ± {value.std:.{DECIMALS}f}", bold, suffix)
    if isinstance(value, (tuple, list)):
        if len(value) != 2:
            raise ValueError(f"a metric value pair must be (mean, std), got {value!r}")
        if value[0] is None:
            return Cell(MISSING)
        std = MISSING if value[1] is None else f"{float(value[1]):.{DECIMALS}f}"
        return Cell(f"{float(value[0]):.{DECIMALS}f} ± {std}", bold)
    if value is None:
        return Cell(MISSING)
    return Cell(f"{float(value):.{DECIMALS}f}", bold)


def metric_cells(
    rows: Mapping[str, Mapping[str, Any]], keys: Sequence[str] = METRIC_KEYS, name_header: str = "Method"
) -> tuple[list[str], list[list[Cell]]]:
    """Headers and cells of the metrics table: one row per name, best value per column marked bold.

    Nothing is bold in a column with fewer than two values (there is nothing to compare).
    """
    columns = [column(k) for k in keys]
    names = list(rows)
    best = {}
    for key, col in zip(keys, columns):
        ranked = [
            round(c, DECIMALS) for c in (_center(rows[n].get(key)) for n in names) if c is not None and math.isfinite(c)
        ]
        if len(ranked) >= 2:
            best[key] = min(ranked) if col.lower_is_better else max(ranked)
    cells = []
    for name in names:
        row = [Cell(str(name))]
        for key in keys:
            value = rows[name].get(key)
            center = _center(value)
            bold = center is not None and math.isfinite(center) and round(center, DECIMALS) == best.get(key)
            row.append(_metric_cell(value, bold))
        cells.append(row)
    return [name_header] + [c.header for c in columns], cells


def format_bytes(n: float) -> str:
    """Decimal units: ``532 B``, ``12.3 kB``, ``4.56 MB``, ``120.0 GB``."""
    if n < 1000:
        return f"{int(n)} B"
    unit, scale = next(((u, s) for u, s in (("kB", 1e3), ("MB", 1e6)) if n < 1000 * s), ("GB", 1e9))
    value = n / scale
    return f"{value:.2f} {unit}" if value < 10 else f"{value:.1f} {unit}"


def _edge_cell(key: str, value: Any) -> Cell:
    if key == "last_contact_s":
        return Cell("never" if value is None else f"{float(value):.1f} s ago")
    if value is None:
        return Cell(MISSING)
    if key == "bytes":
        return Cell(format_bytes(float(value)))
    return Cell(str(value))


def edge_cells(edges: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[Cell]]]:
    """Headers and cells of the per-edge communication table, edges in the order given."""
    headers = [h for _, h in EDGE_COLUMNS]
    cells = [[_edge_cell(k, e.get(k)) for k, _ in EDGE_COLUMNS] for e in edges]
    return headers, cells


# -- writers ------------------------------------------------------------------------------------------------
def _md_text(cell: Cell) -> str:
    text = cell.text.replace("|", "\\|")
    return (f"**{text}**" if cell.bold else text) + cell.suffix.replace("|", "\\|")


def to_markdown(headers: Sequence[str], cells: Sequence[Sequence[Cell]], left: int = 1) -> str:
    """GitHub markdown table, padded so columns also line up in plain text; the first ``left`` columns are
    left-aligned, the others right-aligned. Ends without a newline."""
    texts = [[_md_text(c) for c in row] for row in cells]
    widths = [max([len(h), 3] + [len(r[j]) for r in texts]) for j, h in enumerate(headers)]

    def line(items: Sequence[str]) -> str:
        padded = [s.ljust(w) if j < left else s.rjust(w) for j, (s, w) in enumerate(zip(items, widths))]
        return "| " + " | ".join(padded) + " |"

    rule = (
        "|"
        + "|".join(("-" * (w + 1) + ":") if j >= left else (":" + "-" * (w + 1)) for j, w in enumerate(widths))
        + "|"
    )
    return "\n".join([line(headers), rule] + [line(r) for r in texts])


def to_rich(
    headers: Sequence[str],
    cells: Sequence[Sequence[Cell]],
    title: str | None = None,
    left: int = 1,
    caption: str | None = None,
) -> Table:
    """The same table for a terminal (bold cells in bold green); cell text is never read as rich markup."""
    table = Table(title=title, caption=Text(caption) if caption else None)
    for j, h in enumerate(headers):
        table.add_column(h, justify="left" if j < left else "right")
    for row in cells:
        table.add_row(*(Text(c.text, style="bold green" if c.bold else "") + Text(c.suffix, style="dim") for c in row))
    return table


def metrics_markdown(
    rows: Mapping[str, Mapping[str, Any]],
    keys: Sequence[str] = METRIC_KEYS,
    name_header: str = "Method",
    *,
    protocol: str,
) -> str:
    """Markdown metrics table, one row per name (method or agent), then a line naming the evaluation
    ``protocol`` that scored them (``protocols.protocol_caption``); see the module docstring for values."""
    return to_markdown(*metric_cells(rows, keys, name_header)) + "\n\n" + protocol_caption(protocol)


def metrics_rich_table(
    rows: Mapping[str, Mapping[str, Any]],
    keys: Sequence[str] = METRIC_KEYS,
    name_header: str = "Method",
    title: str | None = None,
    *,
    protocol: str,
) -> Table:
    """:func:`metrics_markdown` as a ``rich`` table (the protocol line as its caption)."""
    return to_rich(*metric_cells(rows, keys, name_header), title=title, caption=protocol_caption(protocol))


def edges_markdown(edges: Sequence[Mapping[str, Any]]) -> str:
    """Markdown per-edge communication table (edge dicts as in the module docstring)."""
    return to_markdown(*edge_cells(edges), left=3)


def edges_rich_table(edges: Sequence[Mapping[str, Any]], title: str | None = None) -> Table:
    """:func:`edges_markdown` as a ``rich`` table."""
    return to_rich(*edge_cells(edges), title=title, left=3)
