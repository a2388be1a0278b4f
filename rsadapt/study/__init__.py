"""The generalisation study as a command: train (or reuse) every model, evaluate it on every test set,
write the tables (Markdown, CSV) with best / second / in-domain marks and the supervised-vs-unsupervised
scatter plot. See :mod:`rsadapt.study.config` for the config and :mod:`rsadapt.study.tables` for the layout."""
from .config import StudyConfig, StudyModel, TestSet, load_study, parse_study
from .runner import run_study, study_domains, train_or_reuse, write_outputs
from .tables import Cell, Row, build_table, csv_table, markdown_table, rank_cells, scatter_plot, scatter_points

__all__ = ["run_study", "load_study", "parse_study", "StudyConfig", "StudyModel", "TestSet", "study_domains",
           "train_or_reuse", "write_outputs", "build_table", "rank_cells", "markdown_table", "csv_table",
           "scatter_points", "scatter_plot", "Row", "Cell"]
