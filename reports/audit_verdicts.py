"""What the audit's numbers mean to a reader: a human label per quantity, what good and bad
values look like, and a verdict (good / fair / poor) where the scale has one.

    rows = summary_rows(summary)   # [{"label", "value", "verdict", "guide", "key"}, ...]

The bands are rules of thumb for reading the page, not gates (`xpoint audit --min-purity` and
friends are the gates): purity, consistency, stability and specificity are fractions where 1 is
ideal and below 0.5 a prototype mostly looks at something else; counts of dead, duplicate and
few-point prototypes are best at 0 and poor above a tenth of the prototypes; deletion and
insertion areas are positive when the evidence order matters more than a random one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

GOOD, FAIR, POOR, NONE = "good", "fair", "poor", "none"


@dataclass(frozen=True)
class Quality:
    """One quantity of the audit summary.

    path: where it sits in the summary ("means.purity", "counts.dead", "consistency_score").
    label: what the page calls it.
    guide: what good and bad values look like.
    verdict: value, summary -> GOOD / FAIR / POOR (None: no scale, only shown).
    share: a count shown beside its share of the prototypes.
    """

    path: str
    label: str
    guide: str
    verdict: Callable[[float, Mapping[str, Any]], str] | None = None
    share: bool = False


def _fraction(good: float, fair: float) -> Callable[[float, Mapping[str, Any]], str]:
    def rule(v: float, _summary: Mapping[str, Any]) -> str:
        return GOOD if v >= good else FAIR if v >= fair else POOR

    return rule


def _few(v: float, summary: Mapping[str, Any]) -> str:
    """Counts of bad prototypes: 0 good, up to a tenth fair, more poor."""
    total = max(1, int((summary.get("counts") or {}).get("prototypes") or 1))
    return GOOD if v == 0 else FAIR if v <= 0.1 * total else POOR


def _share_of_prototypes(good: float, fair: float) -> Callable[[float, Mapping[str, Any]], str]:
    def rule(v: float, summary: Mapping[str, Any]) -> str:
        total = max(1, int((summary.get("counts") or {}).get("prototypes") or 1))
        return _fraction(good, fair)(v / total, summary)

    return rule


def _area(v: float, _summary: Mapping[str, Any]) -> str:
    return GOOD if v >= 0.05 else FAIR if v > 0 else POOR


_FRACTION_GUIDE = "1 is ideal; good ≥ {good}, poor < {fair}"

QUALITIES: tuple[Quality, ...] = (
    Quality("metrics.mIoU", "Segmentation quality on the audit data (mIoU)",
            "higher is better; compare with a baseline model on the same split"),
    Quality("metrics.mAP", "Ranking quality on the audit data (mAP)",
            "higher is better; compare with a baseline model on the same split"),
    Quality("means.purity", "Purity: share of a prototype's strongest points on its own affordance",
            _FRACTION_GUIDE.format(good=0.7, fair=0.5) + " (then it mostly looks at "
            "another affordance)", _fraction(0.7, 0.5)),
    Quality("means.best_purity", "Purity towards the affordance it looks at most",
            "close to purity: it looks at its own class; much higher: it looks at another one",
            _fraction(0.7, 0.5)),
    Quality("means.part_purity", "Part purity: share of its strongest points on one part",
            _FRACTION_GUIDE.format(good=0.7, fair=0.5) + "; – without part ids",
            _fraction(0.7, 0.5)),
    Quality("counts.label_aligned", "Prototypes that look at their own affordance",
            "all of them is ideal; good ≥ 80 %, poor < 50 % of the prototypes",
            _share_of_prototypes(0.8, 0.5), share=True),
    Quality("counts.part_related", "Part-related prototypes (purity > 0.5)",
            "all of them is ideal; good ≥ 80 %, poor < 50 % of the prototypes",
            _share_of_prototypes(0.8, 0.5), share=True),
    Quality("consistency_score", "Consistent prototypes (share of those that can be judged)",
            _FRACTION_GUIDE.format(good=0.8, fair=0.5) + ": a consistent prototype lands "
            "on its affordance in ≥ 80 % of the shapes that have it", _fraction(0.8, 0.5)),
    Quality("means.consistency", "Consistency, mean over prototypes",
            _FRACTION_GUIDE.format(good=0.8, fair=0.5), _fraction(0.8, 0.5)),
    Quality("means.stability_jitter", "Stability under jitter (overlap of the strongest points)",
            _FRACTION_GUIDE.format(good=0.8, fair=0.5) + ": small noise should not move "
            "what a prototype fires on", _fraction(0.8, 0.5)),
    Quality("means.stability_resample", "Stability under resampling (75 % of the points)",
            _FRACTION_GUIDE.format(good=0.8, fair=0.5), _fraction(0.8, 0.5)),
    Quality("means.stability_rotation", "Stability under a 10° rotation about up",
            _FRACTION_GUIDE.format(good=0.8, fair=0.5), _fraction(0.8, 0.5)),
    Quality("means.specificity", "Class specificity of the head weights",
            _FRACTION_GUIDE.format(good=0.8, fair=0.5) + ": a prototype should vote for "
            "one affordance", _fraction(0.8, 0.5)),
    Quality("counts.dead", "Dead prototypes (most active at < 1 % of their class's points)",
            "0 is ideal; poor above a tenth of the prototypes", _few, share=True),
    Quality("counts.redundant", "Redundant duplicates (prototypes that repeat another)",
            "0 is ideal; poor above a tenth of the prototypes", _few, share=True),
    Quality("counts.few_points", "Prototypes firing on very few points",
            "0 is ideal; such a prototype reacts to a point, not a part", _few, share=True),
    Quality("faithfulness.deletion", "Deletion faithfulness (area between the curves)",
            "positive: removing the points with the most evidence hurts more than random "
            "removal (good ≥ 0.05); ≤ 0: the evidence does not explain the prediction", _area),
    Quality("faithfulness.insertion", "Insertion faithfulness (area between the curves)",
            "positive: inserting the points with the most evidence helps more than random "
            "insertion (good ≥ 0.05); ≤ 0 is poor", _area),
    Quality("means.suppression_drop_mIoU", "mIoU lost when one prototype is switched off (mean)",
            "larger: prototypes carry the prediction; near 0: each is replaceable"),
    Quality("means.effective_support", "Effective points a prototype fires on (mean)",
            "compare with the support size; far below it: point-like prototypes"),
    Quality("counts.caps", "Caps (density peaks at the anchor)",
            "the usual kind; most prototypes are caps after projection", share=True),
    Quality("counts.rings", "Rings (fire at a fixed angle from the anchor)",
            "harder to read: what they fire on is not their anchor", share=True),
    Quality("means.mu", "μ, mean over prototypes", "≥ 0.9: caps; lower: rings"),
    Quality("means.sigma", "σ, mean over prototypes", "the width of the densities"),
)  # fmt: skip
"""Every quantity the page shows, in the order shown."""

THRESHOLD_LABELS = {
    "min_purity": "mean purity at least",
    "min_consistency": "share of consistent prototypes at least",
    "max_dead": "dead prototypes at most",
    "max_duplicates": "redundant duplicates at most",
}


def lookup(summary: Mapping[str, Any], path: str) -> Any:
    """The value at a dotted path of the summary (faithfulness.* reads the overall area)."""
    if path.startswith("faithfulness."):
        faith = summary.get("faithfulness") or {}
        return ((faith.get("overall") or {}).get(path.split(".", 1)[1]) or {}).get("area")
    value: Any = summary
    for part in path.split("."):
        if not isinstance(value, Mapping):
            return None
        value = value.get(part)
    return value


def _finite(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def summary_rows(summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One row per quantity present in the summary: label, value, share, verdict, guide."""
    total = (summary.get("counts") or {}).get("prototypes") or 0
    rows = []
    for q in QUALITIES:
        raw = lookup(summary, q.path)
        if raw is None and q.path.startswith(("faithfulness.", "means.suppression")):
            continue  # not computed in this audit
        value = _finite(raw)
        verdict = NONE if q.verdict is None or value is None else q.verdict(value, summary)
        rows.append(
            {
                "key": q.path,
                "label": q.label,
                "value": value,
                "share": value / total if q.share and value is not None and total else None,
                "verdict": verdict,
                "guide": q.guide,
            }
        )
    return rows


def overall(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """How many quantities are good, fair, poor; the poor ones' labels."""
    counts = {v: sum(1 for r in rows if r["verdict"] == v) for v in (GOOD, FAIR, POOR)}
    return {**counts, "poor_labels": [r["label"] for r in rows if r["verdict"] == POOR]}
