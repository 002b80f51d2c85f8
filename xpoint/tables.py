"""The paper's per-class table (Table 2 layout) as monospaced text.

`format_table(metrics)` prints one model, `format_table(left, right, names)` two side by side with
the signed change in mIoU, from the metrics dicts of `xpoint.evaluate.evaluate_model`. Rows: the
18 affordances, No Label (multi-class models), "Average" (the means over the 18 affordances, the
benchmark's) and "Average (19 rows)" (the paper's mean with No Label, when the metrics have it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from xpoint.affordances import AFFORDANCES, NO_LABEL

TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mIoU", "aIoU"),
    ("mAP", "AP"),
    ("mAUC", "AUC"),
    ("MSE", "MSE"),
)
"""(column title, key in a per-class metrics dict), in the paper's order."""

_AVERAGE_KEYS = {"aIoU": "mIoU", "AP": "mAP", "AUC": "mAUC", "MSE": "MSE_mean"}


_AVERAGE_19_KEYS = {"aIoU": "mIoU_19", "AP": "mAP_19", "AUC": "mAUC_19", "MSE": "MSE_mean_19"}
AVERAGE_LABELS = ("Average", "Average (19 rows)")
"""The average rows: over the 18 affordances, and the paper's mean of its 19 rows."""


def _display_name(name: str) -> str:
    """`wrap_grasp` -> `Wrap grasp`, `no_label` -> `No Label` (the paper's spelling)."""
    if name == NO_LABEL:
        return "No Label"
    return name.replace("_", " ").capitalize()


def _number(value: Any) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return math.nan
    return value


def _cell(value: Any, key: str) -> str:
    """A percentage with 1 decimal, or an MSE with 3 decimals; `-` for a skipped (NaN) value."""
    value = _number(value)
    if math.isnan(value):
        return "-"
    return f"{value:.3f}" if key == "MSE" else f"{100.0 * value:.1f}"


def _rows(metrics: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(label, {AP, AUC, aIoU, MSE}) per table row: affordances, No Label, Average."""
    per_class = metrics.get("per_class", {})
    rows = [(_display_name(a), dict(per_class.get(a, {}))) for a in AFFORDANCES]
    if isinstance(metrics.get("no_label"), Mapping):
        rows.append((_display_name(NO_LABEL), dict(metrics["no_label"])))
    average = {key: metrics.get(source) for key, source in _AVERAGE_KEYS.items()}
    rows.append((AVERAGE_LABELS[0], average))
    if metrics.get("mIoU_19") is not None or metrics.get("mAP_19") is not None:
        rows.append(
            (AVERAGE_LABELS[1], {k: metrics.get(src) for k, src in _AVERAGE_19_KEYS.items()})
        )
    return rows


def format_table(
    metrics: Mapping[str, Any],
    compare: Mapping[str, Any] | None = None,
    names: Sequence[str] = ("Baseline", "Prototypical"),
) -> str:
    """The paper's per-class table (Table 2) as monospaced text.

    Rows: the 18 affordances, No Label (when the metrics have it: multi-class models), and
    Average (mIoU / mAP / mAUC are the benchmark's means over the 18 affordances; the MSE column
    averages the per-class MSE like the paper, and the footer gives the benchmark's summed MSE).
    Columns: mIoU, mAP, mAUC in percent (1 decimal), MSE (3 decimals); `-` marks a class that no
    sample contains (skipped by the protocol).

    Args:
        metrics: a dict from `evaluate_model` (the left model).
        compare: a second such dict (the right model). Then both models are printed side by
            side, headed by `names`, with a last column "Change in mIoU": right minus left, in
            percentage points, signed. The paper puts the baseline left and the prototypical
            model right.
        names: headings of the left and right model (only used with `compare`).

    Returns:
        The table, lines joined by newlines, ending with a footer on the split and sample count.
    """
    if compare is not None and len(names) != 2:
        raise ValueError(f"names must hold two headings, got {list(names)}")
    models = [metrics] if compare is None else [metrics, compare]
    row_sets = [_rows(m) for m in models]
    labels = [label for label, _ in row_sets[0]]
    if compare is not None:  # a No Label row present in only one of the two dicts
        right_labels = [label for label, _ in row_sets[1]]
        averages = [a for a in AVERAGE_LABELS if a in labels or a in right_labels]
        labels = (
            [label for label in labels if label not in AVERAGE_LABELS]
            + [label for label in right_labels if label not in labels + list(AVERAGE_LABELS)]
            + averages
        )
    lookups = [dict(rows) for rows in row_sets]
    width = max(len("Affordances"), *(len(label) for label in labels))
    colw = 7
    head = " ".join(title.rjust(colw) for title, _ in TABLE_COLUMNS)
    lines: list[str] = []
    if compare is not None:
        block = len(head)
        left, right = str(names[0]), str(names[1])
        lines.append(
            " " * width
            + "  "
            + left[:block].center(block)
            + "  "
            + right[:block].center(block)
            + "  "
            + "Change in".rjust(9)
        )
        lines.append(
            "Affordances".ljust(width) + "  " + head + "  " + head + "  " + "mIoU".rjust(9)
        )
    else:
        lines.append("Affordances".ljust(width) + "  " + head)
    rule = "-" * len(lines[-1])
    lines.append(rule)
    for label in labels:
        if label == AVERAGE_LABELS[0]:
            lines.append(rule)
        cells = []
        for lookup in lookups:
            row = lookup.get(label, {})
            cells.append(" ".join(_cell(row.get(key), key).rjust(colw) for _, key in TABLE_COLUMNS))
        line = label.ljust(width) + "  " + "  ".join(cells)
        if compare is not None:
            a = _number(lookups[0].get(label, {}).get("aIoU"))
            b = _number(lookups[1].get(label, {}).get("aIoU"))
            change = "-" if math.isnan(a) or math.isnan(b) else f"{100.0 * (b - a):+.2f}"
            line += "  " + change.rjust(9)
        lines.append(line)
    lines.append(rule)
    lines.extend(_footer(models, names if compare is not None else None))
    return "\n".join(lines)


def _footer(models: Sequence[Mapping[str, Any]], names: Sequence[str] | None) -> list[str]:
    """Sample counts, the summed MSE, skipped classes, and the reminder that this is val."""
    out = []
    for i, m in enumerate(models):
        prefix = f"{names[i]}: " if names is not None else ""
        skipped = m.get("skipped_classes")
        if isinstance(skipped, (list, tuple)):
            skipped_text = ", ".join(map(str, skipped)) if skipped else "none"
        elif skipped is None:
            skipped_text = "none"
        else:
            skipped_text = str(skipped)
        samples = m.get("num_samples", "?")
        mse_sum = _number(m.get("MSE_sum"))
        mse_text = "-" if math.isnan(mse_sum) else f"{mse_sum:.3f}"
        out.append(
            f"{prefix}{samples} shapes; MSE summed over classes (benchmark) {mse_text}; "
            f"classes without positives (skipped) {skipped_text}"
        )
    out.append(
        "mIoU/mAP/mAUC in %, MSE as a fraction; on the given split (for "
        "3D-AffordanceNet: val, the test split is unreleased)."
    )
    return out


def percent(share: float) -> str:
    """A share as a percentage with one decimal: 0.1234 -> "12.3%"."""
    return f"{100 * share:.1f}%"


__all__ = ["AVERAGE_LABELS", "TABLE_COLUMNS", "format_table", "percent"]
