"""explanation.json, explanation.png and explanation.html from one `Explanation`.

    files = write_explanation_files(expl, Path("out"))
    # {"json": out/explanation.json, "png": out/explanation.png, "html": out/explanation.html}

The HTML page is self-contained and works offline: the stylesheet and the viewer's JavaScript
are inlined, the PNG is a data URI, and the point data sits in `<script type="application/json">`
blocks (base64 float32). Templates are Jinja2 with autoescaping on, so every string that comes
from the data (shape names, ids, categories, paths) is escaped; JSON embedded in a script block
has `<`, `>` and `&` written as \\u escapes so it cannot close the block.

The page sections (an overview viewer with every map of the input, one card per predicted
affordance with its prototypes' table, heatmaps and training examples, and the JSON) are also used
by the shape pages of `xpoint report` (`xpoint.reports.report`), through `explanation_context`.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Callable, Mapping
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from markupsafe import Markup

from xpoint.affordances import AFFORDANCES, CLASS_NAMES
from xpoint.explain.palette import AFFORDANCE_COLORS
from xpoint.reports.viewer import (
    Layer,
    nan_to_none,
    page_css,
    viewer_block,
    viewer_config_block,
    viewer_js,
)

if TYPE_CHECKING:  # pragma: no cover
    import jinja2

    from xpoint.explain.types import Explanation

MAX_EXAMPLE_VIEWERS = 3
"""Interactive training-example viewers per prototype (the table lists them all)."""


# ---------------------------------------------------------------------------- templates


def short_number(value: Any, digits: int = 3, *, integers: bool = False) -> str:
    """A short number for a page: `digits` significant digits, scientific notation below
    10^-(digits-1) and from 10^5; '–' for None, NaN and infinities; a non-number as its text.

    With `integers` (the audit's format), booleans print as True / False and whole numbers
    below 10^6 as integers."""
    if value is None:
        return "–"
    if integers and isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(v):
        return "–"
    if integers and v == int(v) and abs(v) < 10**6:
        return str(int(v))
    if v != 0 and (abs(v) < 10 ** -(digits - 1) or abs(v) >= 10**5):
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}"


def _num(value: Any, digits: int = 3) -> str:
    """Jinja filter `num`: `short_number`."""
    return short_number(value, digits)


def _score(value: Any) -> str:
    """Jinja filter: scores and probabilities, always two decimals."""
    if value is None:
        return "–"
    v = float(value)
    return f"{v:.2f}" if math.isfinite(v) else "–"


def _signed(value: Any) -> str:
    """Jinja filter: a contribution or logit, signed, three decimals."""
    if value is None:
        return "–"
    v = float(value)
    return f"{v:+.3f}" if math.isfinite(v) else "–"


def _pct(value: Any) -> str:
    """Jinja filter: a fraction as a percentage."""
    if value is None:
        return "–"
    v = float(value)
    if not math.isfinite(v):
        return "–"
    return f"{100 * v:.0f}%" if v == 0 or abs(v) >= 0.01 else f"{100 * v:.1f}%"


@lru_cache(maxsize=1)
def environment() -> jinja2.Environment:
    """The Jinja2 environment of every xpoint page: package templates, autoescape on."""
    import jinja2

    env = jinja2.Environment(
        loader=jinja2.PackageLoader("xpoint.reports", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=False,
        lstrip_blocks=False,
    )
    env.filters["num"] = _num
    env.filters["pct"] = _pct
    env.filters["score"] = _score
    env.filters["signed"] = _signed
    return env


def render_page(template: str, *, assets_href: str | None = None, **context: Any) -> str:
    """Render a page template with the shared assets.

    Args:
        template: the template file name in `reports/templates`.
        assets_href: a relative folder holding `style.css` and `viewer.js`; None inlines them
            (one self-contained file).
        context: the template's variables.
    """
    import xpoint

    js = viewer_js()
    if "</script" in js.lower():  # would end the inline block early
        raise RuntimeError("viewer.js must not contain '</script'")
    return (
        environment()
        .get_template(template)
        .render(
            assets_href=assets_href,
            css=Markup(page_css()),
            js=Markup(js),
            viewer_config=viewer_config_block(),
            version=xpoint.__version__,
            **context,
        )
    )


def png_data_uri(path: str | Path) -> str:
    """A `data:image/png;base64,...` URI of a PNG file."""
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def json_text(data: Mapping[str, Any]) -> str:
    """Pretty, valid JSON of an explanation document (NaN and infinities become null)."""
    return json.dumps(nan_to_none(dict(data)), indent=2, ensure_ascii=False, allow_nan=False)


# ---------------------------------------------------------------------------- context


def _label(name: str) -> str:
    return name.replace("_", " ")


def _color(name: str) -> str:
    try:
        return AFFORDANCE_COLORS[CLASS_NAMES.index(name)]
    except ValueError:
        return AFFORDANCE_COLORS[-1]


def input_layers(expl: Explanation) -> dict[str, Layer]:
    """Every map of the input for its overview viewer: predicted affordance, ground truth (when
    known), each predicted affordance's probability, each reported prototype's heatmap (unfamiliar
    points crossed) and the familiarity mask."""
    from xpoint.reports.figures import label_classes

    unfamiliar = ~np.asarray(expl.familiar, dtype=bool)
    layers: dict[str, Layer] = {
        "predicted affordance": Layer(np.asarray(expl.predicted), "affordance")
    }
    if expl.labels is not None:
        layers["ground truth"] = Layer(label_classes(expl.labels), "affordance")
    seen: set[int] = set()
    for aff in expl.json_dict().get("affordances") or []:
        name = str(aff.get("name", ""))
        if name in AFFORDANCES:
            col = AFFORDANCES.index(name)
            layers[f"probability of {_label(name)}"] = Layer(
                np.asarray(expl.probabilities)[:, col], "heatmap", vmin=0.0, vmax=1.0
            )
        for proto in aff.get("prototypes") or []:
            j = int(proto["prototype"])
            if j in seen or j not in expl.heatmaps:
                continue
            seen.add(j)
            layers[f"prototype {j} ({_label(name)}) activation"] = Layer(
                np.asarray(expl.heatmaps[j]),
                "heatmap",
                mark=unfamiliar,
                mark_style="cross",
                vmin=0.0,
            )
    layers["familiarity"] = Layer(
        unfamiliar, "mask", labels=("familiar", "unfamiliar: no training case")
    )
    return layers


def _kv_rows(d: Mapping[str, Any], keys: list[tuple[str, str]]) -> list[tuple[str, str]]:
    rows = []
    for key, label in keys:
        value = d.get(key)
        if value is None or value == "":
            continue
        if isinstance(value, bool):
            value = "yes" if value else "no"
        elif isinstance(value, float):
            value = _num(value, 4)
        elif isinstance(value, (list, tuple)):
            value = ", ".join(_num(v, 4) if isinstance(v, float) else str(v) for v in value)
        rows.append((label, str(value)))
    return rows


def _proto_context(
    expl: Explanation,
    p: Mapping[str, Any],
    i: int,
    prefix: str,
    main_id: str,
    name: str,
    top: float,
    max_example_viewers: int,
) -> dict[str, Any]:
    """One prototype row of an affordance card, with its viewers."""
    points = np.asarray(expl.points, dtype=np.float32)
    unfamiliar = ~np.asarray(expl.familiar, dtype=bool)
    j = int(p["prototype"])
    heat = expl.heatmaps.get(j)
    input_viewer = Markup("")
    if heat is not None:
        input_viewer = viewer_block(
            f"{prefix}-a{i}-p{j}-input",
            points,
            {
                f"prototype {j} activation": Layer(
                    np.asarray(heat), "heatmap", mark=unfamiliar, mark_style="cross", vmin=0.0
                ),
                "predicted affordance": Layer(np.asarray(expl.predicted), "affordance"),
            },
            title=f"on this {name}: a={_num(p.get('activation'))}",
            coords_from=main_id,
            css_class="xp-small",
        )
    viewers = []
    for k, ex in enumerate(expl.examples.get(j, [])[:max_example_viewers]):
        patch = np.zeros(len(ex.coords), dtype=bool)
        patch[np.asarray(ex.patch, dtype=np.int64)] = True
        viewers.append(
            viewer_block(
                f"{prefix}-a{i}-p{j}-e{k}",
                np.asarray(ex.coords, dtype=np.float32),
                {
                    f"prototype {j} activation": Layer(
                        np.asarray(ex.heatmap), "heatmap", mark=patch, vmin=0.0
                    ),
                    "patch": Layer(patch, "mask", labels=("shape", "prototype's patch")),
                },
                title=f"{ex.category} {ex.shape_id} · a={_num(ex.activation)}",
                css_class="xp-small",
            )
        )
    return {
        **p,
        "bar": _bar(p, top),
        "training_examples": list(p.get("training_examples") or []),
        "input_viewer": input_viewer,
        "example_viewers": viewers,
        "examples_total": len(expl.examples.get(j, [])),
    }


def _orientation_text(o: Mapping[str, Any] | None) -> str | None:
    """One sentence on how the shape was turned to y-up."""
    if not o:
        return None
    if o.get("requested") != "auto":
        return f"The file's {o.get('up', 'y')} axis is treated as up (--up {o.get('up', 'y')})."
    margin = o.get("margin")
    sure = "uncertain: check the pictures, or pass --up" if o.get("uncertain") else "clear"
    return (
        f"--up auto chose the file's {o.get('up')} axis as up (margin {_num(margin)} over the "
        f"runner-up; {sure})."
    )


INPUT_ROWS = [
    ("path", "file"),
    ("format", "format"),
    ("category", "category"),
    ("shape_id", "shape id"),
    ("original_points", "points"),
    ("model_points", "model points"),
    ("centroid", "centroid"),
    ("scale", "scale"),
]
"""(key, label) of the input table's rows."""
MODEL_ROWS = [
    ("path", "file"),
    ("sha256", "sha256"),
    ("backbone", "backbone"),
    ("task", "task"),
    ("num_prototypes", "prototypes"),
    ("projected", "projected"),
]
"""(key, label) of the model table's rows (then `FAMILIARITY_ROWS`)."""
FAMILIARITY_ROWS = [
    ("threshold", "familiarity threshold"),
    ("threshold_source", "threshold from"),
]


def _bar(p: Mapping[str, Any], top: float) -> float:
    """A contribution's bar length in percent of the largest one, `top`."""
    return round(100 * abs(float(p.get("contribution") or 0.0)) / top, 1)


def _affordance_context(
    expl: Explanation,
    aff: Mapping[str, Any],
    i: int,
    prefix: str,
    main_id: str,
    name: str,
    max_example_viewers: int,
    affordance_png: Callable[[int], str | None] | None,
) -> dict[str, Any]:
    """One affordance card: its numbers, prototype rows (with viewers) and evidence against."""
    aname = str(aff.get("name", ""))
    listed = list(aff.get("prototypes") or [])
    against = list(aff.get("against") or [])
    top = max([abs(float(p.get("contribution") or 0.0)) for p in listed + against] + [1e-12])
    protos = [
        _proto_context(expl, p, i, prefix, main_id, name, top, max_example_viewers) for p in listed
    ]
    return {
        "name": aname,
        "label": _label(aname),
        "color": _color(aname),
        "score": aff.get("score"),
        "points": aff.get("points"),
        "fraction": aff.get("fraction"),
        "iou": aff.get("iou"),
        "unfamiliar_fraction": aff.get("unfamiliar_fraction"),
        "sentence": str(aff.get("sentence") or ""),
        "prototypes": protos,
        "against": [{**p, "bar": _bar(p, top)} for p in against],
        "logit": aff.get("logit"),
        "bias": aff.get("bias"),
        "evidence_for": aff.get("evidence_for"),
        "evidence_against": aff.get("evidence_against"),
        "looks_like": list(aff.get("looks_like") or []),
        "png": affordance_png(i) if affordance_png else None,
    }


def explanation_context(
    expl: Explanation,
    *,
    prefix: str = "v",
    affordance_png: Callable[[int], str | None] | None = None,
    max_example_viewers: int = MAX_EXAMPLE_VIEWERS,
    text: str | None = None,
) -> dict[str, Any]:
    """What the `_explanation.html.j2` macros draw, as plain values and viewer Markup.

    Args:
        expl: the explanation.
        prefix: viewer id prefix (unique per page).
        affordance_png: i -> the image src of affordance i's PNG row, or None for none.
        max_example_viewers: interactive training-example viewers per prototype.
        text: `json_text` of the explanation when the caller has it already (it wrote
            explanation.json), so that the page does not encode it again.
    """
    data = expl.json_dict()
    inp = dict(data.get("input") or {})
    model = dict(data.get("model") or {})
    fam = dict(data.get("familiarity") or {})
    name = str(inp.get("name") or "shape")
    points = np.asarray(expl.points, dtype=np.float32)
    main_id = f"{prefix}-input"
    unfamiliar = ~np.asarray(expl.familiar, dtype=bool)
    main_viewer = viewer_block(main_id, points, input_layers(expl), title=name)
    affordances = [
        _affordance_context(
            expl, aff, i, prefix, main_id, name, max_example_viewers, affordance_png
        )
        for i, aff in enumerate(data.get("affordances") or [])
    ]
    text = json_text(data) if text is None else text
    input_rows = _kv_rows(inp, INPUT_ROWS)
    model_rows = _kv_rows(model, MODEL_ROWS) + _kv_rows(fam, FAMILIARITY_ROWS)
    return {
        "name": name,
        "points": int(points.shape[0]),
        "model_name": Path(str(model.get("path") or "model")).name,
        "projected": bool(model.get("projected")),
        "unfamiliar_fraction": fam.get(
            "unfamiliar_fraction", float(unfamiliar.mean()) if len(unfamiliar) else None
        ),
        "affordances": affordances,
        "mostly_unfamiliar": bool(
            fam.get("mostly_unfamiliar", (fam.get("unfamiliar_fraction") or 0.0) > 0.5)
        ),
        "orientation": _orientation_text(data.get("orientation")),
        "orientation_uncertain": bool((data.get("orientation") or {}).get("uncertain")),
        "warnings": list(inp.get("warnings") or [])
        + [
            f"{n} points removed before sampling ({k})"
            for k, n in (inp.get("removed") or {}).items()
        ],
        "looks_like": list(data.get("looks_like") or []),
        "main_viewer": main_viewer,
        "input_rows": input_rows,
        "model_rows": model_rows,
        "schema": f"{data.get('schema', 'xpoint.explanation')} v"
        f"{data.get('version', data.get('schema_version', '?'))}",
        "json_text": text,
        "json_kb": max(1, round(len(text.encode("utf-8")) / 1024)),
    }


# ---------------------------------------------------------------------------- the three files


def render_explanation_html(
    expl: Explanation, figure_src: str | None = None, *, text: str | None = None
) -> str:
    """The self-contained explanation page.

    Args:
        figure_src: the explanation PNG as an image src (a data URI), or None to leave it out.
        text: the explanation's `json_text`, when the caller has it (`explanation_context`).
    """
    ex = explanation_context(expl, prefix="v", text=text)
    return render_page(
        "explanation.html.j2", title=f"{ex['name']}: xpoint explanation", ex=ex, figure=figure_src
    )


def write_explanation_files(
    expl: Explanation, out_dir: str | Path, *, png: bool = True, dpi: int = 100
) -> dict[str, Path]:
    """Write explanation.json, explanation.png (unless `png=False`) and explanation.html.

    Each file is written atomically; `out_dir` is created when missing (refusing to overwrite is
    the command's business).

    Returns:
        {"json": path, "png": path, "html": path} (no "png" when `png=False`).
    """
    from xpoint.io import write_text
    from xpoint.reports.figures import render_explanation_png

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {"json": out / "explanation.json"}
    text = json_text(expl.json_dict())
    write_text(files["json"], text + "\n")
    figure = None
    if png:
        files["png"] = out / "explanation.png"
        render_explanation_png(expl, files["png"], dpi=dpi)
        figure = png_data_uri(files["png"])
    files["html"] = out / "explanation.html"
    write_text(files["html"], render_explanation_html(expl, figure, text=text))
    return files
