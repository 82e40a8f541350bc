"""Run report (Markdown + self-contained HTML) with the paper's tables as labelled references.

Entry point: :func:`build_report` with a :class:`ReportInputs`. The published numbers are in
:mod:`pipeline.report.published`.
"""
from pipeline.report.build import SCALE_NOTE, build_document, build_report, scores_table
from pipeline.report.inputs import DEFAULT_REASONS, ReportInputs, read_artifact
from pipeline.report.document import Document, Image, Notes, Table
from pipeline.report.published import ABLATION_CONFIG, PAPER_METRICS, WITHHELD_REFERRAL, label, published_scores

__all__ = ["ReportInputs", "build_report", "build_document", "read_artifact", "scores_table", "DEFAULT_REASONS",
           "SCALE_NOTE", "Document", "Image", "Notes", "Table", "ABLATION_CONFIG", "PAPER_METRICS",
           "WITHHELD_REFERRAL", "label", "published_scores"]
