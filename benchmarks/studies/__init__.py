"""One-off investigations behind design decisions (docs/decisions.md); not part of ``python -m benchmarks run``.
Each writes to ``benchmarks/studies/results/`` by default: ``python -m benchmarks.studies.<name>``."""

from pathlib import Path

STUDY_RESULTS = Path(__file__).resolve().parent / "results"
