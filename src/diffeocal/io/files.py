"""One-line messages for the edges (the model files, the estimators' errors, the command line). The checks of
input files are :mod:`diffeocal._files`, which the robot files share."""

from __future__ import annotations


def one_line(e, limit: int = 200) -> str:
    """An exception's (or any value's) text for a one-line message: line breaks removed, cut to ``limit``."""
    text = " ".join(str(e).split())
    return text if len(text) <= limit else text[:limit] + "..."
