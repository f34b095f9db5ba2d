"""The alignment report (`datafarm report`): how close generated datasets are to the reference.

`build_report` writes a self-contained folder (report.md, PNG figures, metrics.json); the
measurements are the small array functions of `datafarm.report.metrics`, the figures those of
`datafarm.report.figures`.
"""

from __future__ import annotations

from datafarm.report.build import (
    REFERENCE,
    ReportConfig,
    ReportSummary,
    build_report,
    parse_data_args,
)

__all__ = ["REFERENCE", "ReportConfig", "ReportSummary", "build_report", "parse_data_args"]
