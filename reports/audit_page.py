"""audit.html (and audit.csv / audit.json) from an `xpoint.explain.audit.AuditResult`.

    paths = write_audit_files(result, Path("model.audit"))
    # {"csv": .../audit.csv, "json": .../audit.json, "html": .../audit.html}

The page is one self-contained offline file: the site stylesheet is inlined, the three
matplotlib plots (purity per affordance, the (mu, sigma) scatter of caps and rings, the
deletion / insertion curves) are PNG data URIs, and nothing is loaded from the network. The
template is rendered by Jinja2 with autoescaping on, so every string from the data (shape ids,
paths, names) is escaped. Beside every quantity the page says what good and bad values look like
and gives a verdict (`xpoint.reports.audit_verdicts`); the template is
`reports/templates/audit.html.j2`, rendered by the pages' one Jinja2 environment.
"""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from xpoint.affordances import CLASS_NAMES
from xpoint.reports.audit_verdicts import THRESHOLD_LABELS, overall, summary_rows
from xpoint.reports.explanation_page import short_number

CAP_COLOR = "#c2410c"
RING_COLOR = "#1d4ed8"

_TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("prototype", "j"),
    ("affordance", "class"),
    ("kind", "kind"),
    ("purity", "purity"),
    ("best_affordance", "looks at"),
    ("best_purity", "best purity"),
    ("part_purity", "part purity"),
    ("effective_support", "eff. points"),
    ("few_points", "few points"),
    ("specificity", "specificity"),
    ("consistency", "consistency"),
    ("stability_jitter", "stab. jitter"),
    ("stability_resample", "stab. resample"),
    ("stability_rotation", "stab. rotation"),
    ("mu", "μ"),
    ("sigma", "σ"),
    ("wins", "wins"),
    ("duplicate_of", "dup. of"),
    ("suppression_drop_mIoU", "Δ mIoU"),
    ("top_shape", "top shape"),
)
"""Columns of the page's prototype table (the CSV has them all) and their headings."""

DEFINITIONS: tuple[tuple[str, str], ...] = (
    (
        "support R_j(x)",
        "the k = round(support_fraction × N) points of shape x where prototype j "
        "is most activated (ties to the lower index).",
    ),
    (
        "region G_a(x)",
        "multi-label: points with ground-truth score ≥ 0.5 for a; multi-class: "
        "points whose class by the No Label rule is a.",
    ),
    (
        "purity",
        "mean over j's top-K shapes (by max activation) of |R_j ∩ G_c(j)| / |R_j|; "
        "'looks at' is the class maximising the same mean, 'best purity' its value.",
    ),
    (
        "part purity",
        "max over part ids of the mean share of R_j on that part (NaN without part ids).",
    ),
    (
        "eff. points",
        "mean over the top-K shapes of (Σ act)² / Σ act²: 1 means the prototype fires "
        "on a single point; 'few points' flags values below a quarter of k.",
    ),
    (
        "specificity",
        "w_c(j),j / Σ_c |w_c,j| of the head column; shared prototypes: the largest class's share.",
    ),
    (
        "consistency",
        "share of the shapes holding ≥ k/2 points of c(j) where ≥ half of R_j lies in "
        "G_c(j); consistent when ≥ 0.8.",
    ),
    (
        "stability",
        "mean Jaccard of R_j before / after jitter (σ 0.01, clip 0.05), a 75 % random "
        "resample, or a 10° rotation about up, over the same shapes.",
    ),
    (
        "dead / wins",
        "wins = points where j has the largest activation of all prototypes; dead = wins fewer "
        "than 1 % of its own class's points.",
    ),
    (
        "duplicates",
        "same projected source point, or cosine > 0.95 with |Δμ| < 0.05 and "
        "|Δ log σ| < 0.1 (defaults); redundant = Σ (cluster size − 1).",
    ),
    (
        "deletion / insertion",
        "points predicted as a, removed (re-running the model) or inserted "
        "in order of prototype evidence vs a random order; area = mean gap, positive = faithful.",
    ),
    ("Δ mIoU", "drop of mIoU on the audit data when j's head column is zeroed."),
)


def _png(fig: Any) -> str:
    """A matplotlib figure as a PNG data URI (the figure is closed)."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def purity_figure(table: Any, min_purity: float | None = None) -> Any:
    """Purity of every prototype grouped by its class: a bar per class (mean), a dot per
    prototype (hollow = dead). Returns the matplotlib figure."""
    from xpoint.reports.figures import AFFORDANCE_COLORS

    plt = _pyplot()
    names = [n for n in CLASS_NAMES if n in set(table["affordance"])]
    names += sorted(set(table["affordance"]) - set(names))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.55 * len(names) + 2), 3.6))
    rng = np.random.default_rng(0)
    for x, name in enumerate(names):
        rows = table[table["affordance"] == name]
        values = rows["purity"].to_numpy(dtype=np.float64)
        color = AFFORDANCE_COLORS[CLASS_NAMES.index(name)] if name in CLASS_NAMES else "#888888"
        if np.isfinite(values).any():
            ax.bar(x, np.nanmean(values), color=color, alpha=0.35, width=0.7)
        offsets = x + rng.uniform(-0.22, 0.22, size=len(values))
        dead = rows["dead"].to_numpy(dtype=bool)
        ax.scatter(offsets[~dead], values[~dead], color=color, edgecolor="#1d2230", s=26, zorder=3)
        ax.scatter(
            offsets[dead],
            values[dead],
            facecolor="white",
            edgecolor=color,
            s=26,
            zorder=3,
            label="dead" if x == 0 and dead.any() else None,
        )
    if min_purity is not None:
        ax.axhline(
            min_purity,
            color="#b91c1c",
            linestyle="--",
            linewidth=1,
            label=f"--min-purity {min_purity:g}",
        )
    ax.set_xticks(range(len(names)), names, rotation=40, ha="right")
    ax.set_ylim(-0.03, 1.03)
    ax.set_ylabel("purity")
    ax.grid(axis="y", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=8)
    return fig


def mu_sigma_figure(table: Any, cap_mu: float = 0.9) -> Any:
    """The (mu, sigma) scatter of the prototypes, caps vs rings (x = dead)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    mu = table["mu"].to_numpy(dtype=np.float64)
    sigma = table["sigma"].to_numpy(dtype=np.float64)
    dead = table["dead"].to_numpy(dtype=bool)
    for kind, color in (("cap", CAP_COLOR), ("ring", RING_COLOR)):
        rows = (table["kind"] == kind).to_numpy()
        ax.scatter(
            mu[rows & ~dead],
            sigma[rows & ~dead],
            color=color,
            s=28,
            label=f"{kind}s ({int(rows.sum())})",
            edgecolor="white",
            linewidth=0.5,
        )
        if (rows & dead).any():
            ax.scatter(mu[rows & dead], sigma[rows & dead], color=color, marker="x", s=30)
    ax.axvline(cap_mu, color="#5d6475", linestyle=":", linewidth=1)
    ax.set_xlabel("μ (mean cosine of the prototype's density)")
    ax.set_ylabel("σ")
    if np.all(sigma > 0) and np.nanmax(sigma) / max(np.nanmin(sigma), 1e-12) > 10:
        ax.set_yscale("log")
    else:
        ax.ticklabel_format(axis="y", useOffset=False, style="plain")
        low, high = float(np.nanmin(sigma)), float(np.nanmax(sigma))
        pad = max(0.05 * (high - low), 0.02 * max(abs(high), 1e-3))
        ax.set_ylim(max(0.0, low - pad), high + pad)
    ax.set_xlim(min(-0.05, float(np.nanmin(mu)) - 0.05), 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return fig


def faithfulness_figure(faithfulness: Mapping[str, Any]) -> Any:
    """Deletion and insertion curves (evidence order vs random order) of the whole model."""
    plt = _pyplot()
    overall = faithfulness["overall"]
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4), sharey=True)
    for ax, kind in zip(axes, ("deletion", "insertion")):
        curve = overall[kind]
        t = np.asarray(curve["fractions"], dtype=np.float64)
        ev = np.asarray([np.nan if v is None else v for v in curve["evidence"]], dtype=np.float64)
        rnd = np.asarray([np.nan if v is None else v for v in curve["random"]], dtype=np.float64)
        ax.plot(t, ev, "-o", color=CAP_COLOR, markersize=3, label="prototype evidence order")
        ax.plot(t, rnd, "--", color="#5d6475", label="random order")
        ax.fill_between(t, ev, rnd, color=CAP_COLOR, alpha=0.12)
        area = curve["area"]
        area_text = "n/a" if area is None or not math.isfinite(area) else f"{area:+.3f}"
        ax.set_title(f"{kind} (area {area_text})", fontsize=10)
        ax.set_xlabel(
            "fraction of the covered points " + ("removed" if kind == "deletion" else "present")
        )
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean predicted probability")
    axes[0].legend(fontsize=8, loc="best")
    return fig


def _num(value: Any, digits: int = 3) -> str:
    """Jinja filter `anum`: `short_number` with integers and booleans as such."""
    return short_number(value, digits, integers=True)


def _is_num(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


def _plots(table: Any, summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The page's plots as data URIs, each with its caption and what good and bad look like."""
    limits = {t["name"]: t["threshold"] for t in summary.get("thresholds") or []}
    cap_mu = summary.get("options", {}).get("cap_mu", 0.9)
    plots = [
        {
            "title": "Purity per affordance",
            "src": _png(purity_figure(table, limits.get("min_purity"))),
            "caption": "Bars: the mean purity of the class's prototypes; dots: one per prototype "
            "(hollow = dead).",
            "good": "bars and dots high (near 1): each prototype's strongest points lie on its "
            "own affordance.",
            "bad": "dots below 0.5 (the prototype mostly looks at another affordance), hollow "
            "dots (dead prototypes).",
        },
        {
            "title": "(μ, σ) of the prototypes: caps and rings",
            "src": _png(mu_sigma_figure(table, cap_mu)),
            "caption": f"Caps have μ ≥ {cap_mu} (the density peaks at the "
            "anchor); rings have smaller μ (they fire at a fixed angle from it). "
            "x = dead.",
            "good": "most prototypes caps (right of the dotted line), σ spread over a moderate "
            "range.",
            "bad": "many rings or crosses (dead), or all σ at the floor (flat, near-constant "
            "densities).",
        },
    ]
    faith = summary.get("faithfulness")
    if faith and faith["overall"]["pairs"]:
        plots.append(
            {
                "title": "Deletion and insertion",
                "src": _png(faithfulness_figure(faith)),
                "caption": f"Over {faith['overall']['pairs']} (shape, affordance) pairs: "
                "the mean probability of the affordance on the covered points "
                "that remain (deletion) or were inserted (insertion).",
                "good": "deletion: the evidence-order curve falls below the random one; "
                "insertion: it rises above it (positive areas).",
                "bad": "the curves on top of each other or crossed (areas ≤ 0): the evidence "
                "does not explain the prediction.",
            }
        )
    return plots


def _affordance_rows(summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    per_faith = (summary.get("faithfulness") or {}).get("per_affordance", {})
    rows = []
    for name, row in (summary.get("per_affordance") or {}).items():
        f = per_faith.get(name)
        rows.append(
            {
                **row,
                "name": name,
                "label": str(name).replace("_", " "),
                "deletion": f["deletion"]["area"] if f else None,
                "insertion": f["insertion"]["area"] if f else None,
            }
        )
    return rows


def _prototype_rows(table: Any) -> list[dict[str, Any]]:
    rows = []
    for record in table.to_dict("records"):
        flag = (
            bool(record.get("dead"))
            or bool(record.get("few_points"))
            or record.get("duplicate_of", -1) not in (-1, None)
            or (_is_num(record.get("purity")) and record["purity"] < 0.5)
        )
        cells = []
        for col, _ in _TABLE_COLUMNS:
            value = record.get(col)
            num = _is_num(value)
            text = _num(value) if num else ("–" if value is None else str(value))
            cells.append({"text": text, "num": num})
        rows.append({"flag": flag, "cells": cells})
    return rows


def audit_context(
    table: Any, summary: Mapping[str, Any], title: str | None = None
) -> dict[str, Any]:
    """The template variables of audit.html (plots rendered to data URIs)."""
    import json

    import xpoint
    from xpoint.reports.viewer import nan_to_none

    data, model = summary.get("data", {}), summary.get("model", {})
    counts = summary.get("counts") or {}
    rows_summary = summary_rows(summary)
    provenance = {
        "provenance": summary.get("provenance"),
        "options": summary.get("options", {}),
        "threshold_options": summary.get("threshold_options"),
    }
    return {
        "title": title or "xpoint prototype audit",
        "subtitle": f"{model.get('num_prototypes', '?')} prototypes ({model.get('task', '?')}) "
        f"on {data.get('shapes', '?')} shapes of {data.get('points_per_shape', '?')} points",
        "version": xpoint.__version__,
        "thresholds": [
            {**t, "label": THRESHOLD_LABELS.get(t["name"], t["name"])}
            for t in summary.get("thresholds") or []
        ],
        "passed": bool(summary.get("passed", True)),
        "summary_rows": rows_summary,
        "glance": overall(rows_summary),
        "counts_text": f"{counts.get('prototypes', '?')} prototypes on {data.get('shapes', '?')} "
        f"shapes; {counts.get('consistency_defined', '?')} prototypes could be judged for "
        f"consistency, {counts.get('duplicate_clusters', 0)} duplicate cluster(s); every number "
        "is in audit.json",
        "plots": _plots(table, summary),
        "affordances": _affordance_rows(summary),
        "columns": _TABLE_COLUMNS,
        "rows": _prototype_rows(table),
        "clusters": (summary.get("duplicates") or {}).get("clusters", []),
        "definitions": DEFINITIONS,
        "provenance": json.dumps(nan_to_none(provenance), indent=2, ensure_ascii=False),
    }


def render_audit_html(table: Any, summary: Mapping[str, Any], title: str | None = None) -> str:
    """audit.html as a string: self-contained, offline, every data string escaped.

    Args:
        table: the audit's per-prototype DataFrame.
        summary: the audit's summary dict.
        title: the page title (default "xpoint prototype audit").
    """
    from markupsafe import Markup

    from xpoint.reports.explanation_page import environment
    from xpoint.reports.viewer import page_css

    env = environment().overlay(cache_size=0)  # its own cache: templates bind their filters
    env.filters = {**env.filters, "anum": _num}  # the audit's own number format
    context = audit_context(table, summary, title)
    return env.get_template("audit.html.j2").render(css=Markup(page_css()), **context)


def write_audit_files(
    result: Any, out_dir: str | Path, title: str | None = None
) -> dict[str, Path]:
    """Write audit.csv, audit.json and audit.html into `out_dir` (each file atomically).

    Args:
        result: an `xpoint.explain.audit.AuditResult`.
        out_dir: the folder (created if missing).
        title: the page title.

    Returns:
        {"csv", "json", "html"} -> paths.
    """
    from xpoint.io import write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "audit.csv", "json": out / "audit.json", "html": out / "audit.html"}
    result.write_csv(paths["csv"])
    result.write_json(paths["json"])
    write_text(paths["html"], render_audit_html(result.table, result.summary, title))
    return paths
