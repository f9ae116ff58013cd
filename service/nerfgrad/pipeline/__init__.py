"""Producing scenes: the NeRF (``nerf/``), the density bake, the heads, their evaluation and the
report (docs/architecture.md)."""

#: Where a command writes the report it regenerates unless told: under runs/, which git ignores.
#: reports/ keeps only what the docs show (reports/README.md); a rerun that should replace one of
#: those names --out reports.
REPORTS_DIR = "runs/reports"
