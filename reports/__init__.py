"""reports: PNG and HTML from explanations and audits (builds on explain and xpoint).

    from xpoint.reports import render_explanation_png, write_explanation_files, build_report
    write_explanation_files(expl, "out/")          # explanation.json / .png / .html
    build_report("model.pt", "val.h5", "report/")  # index.html + one page per shape
    check_page("out/explanation.html")             # headless Chromium: drawn points, errors

matplotlib, Jinja2 and torch are imported only inside the functions that need them.
"""

from xpoint.reports.browser import PageCheck, check_page, screenshot
from xpoint.reports.explanation_page import render_explanation_html, write_explanation_files
from xpoint.reports.figures import (
    AFFORDANCE_COLORS,
    affordance_legend,
    explanation_figure,
    render_cloud,
    render_explanation_png,
)
from xpoint.reports.report import ReportSummary, build_report
from xpoint.reports.viewer import Layer, viewer_block

__all__ = [
    "AFFORDANCE_COLORS",
    "Layer",
    "PageCheck",
    "ReportSummary",
    "affordance_legend",
    "build_report",
    "check_page",
    "explanation_figure",
    "render_cloud",
    "render_explanation_html",
    "render_explanation_png",
    "screenshot",
    "viewer_block",
    "write_explanation_files",
]
