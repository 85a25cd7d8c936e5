"""The console entry point `jflex` (see `jflex.report.main`)."""

from .report import main as main
