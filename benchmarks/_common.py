"""What every benchmark shares: where results go, the stamp (commit, machine, date, command line) and the one
writer of ``docs/results/<name>.json`` and ``<name>.md``.

A result file is only worth something if a reader can tell what produced it. ``write_result`` therefore
puts the same stamp at the top of both files: the git commit and whether the tree had uncommitted changes,
the machine (CPU model, cores, OS, Python, JAX and the other numerical packages, load average at the end),
the date (UTC) and the exact command line. History is git's: a rerun overwrites the file.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
FIGURES = ROOT / "docs" / "figures"
# The TIAGo motion-capture set lives beside the repository (``../shared/data/tiago``), not in it.
TIAGO = ROOT.parent / "shared" / "data" / "tiago"


def figures_dir(out: Path) -> Path:
    """Where a benchmark's PNGs go: ``docs/figures`` for the canonical results, else beside the results."""
    return FIGURES if Path(out).resolve() == RESULTS.resolve() else Path(out)


def git_state(root: Path = ROOT) -> dict:
    """``{"commit", "dirty"}`` of the repository at ``root`` (``None`` for both outside a git checkout)."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": bool(status.strip())}


def machine_info() -> dict:
    """The machine and software a number was measured with (``diffeocal.stats.machine`` plus versions)."""
    import jax
    import numpy as np
    import scipy
    import sklearn

    import diffeocal
    from diffeocal.stats import machine

    return {"description": machine(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "diffeocal": diffeocal.__version__, "jax": jax.__version__,
            "jax_devices": [str(d) for d in jax.devices()], "numpy": np.__version__, "scipy": scipy.__version__,
            "scikit-learn": sklearn.__version__,
            "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
            # Timings are wall clock: the load says whether the machine was shared while they ran.
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def command_line(module: str, argv: list[str] | None) -> str:
    """The command that reproduces a run: ``python -m benchmarks.<module> ARGS``."""
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join(["python", "-m", f"benchmarks.{module}", *map(shlex.quote, args)])


def stamp(module: str, argv: list[str] | None = None) -> dict:
    """Commit (and whether the tree was dirty), machine, date and command line of this run."""
    return {**git_state(), "machine": machine_info(),
            "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "command": command_line(module, argv)}


def stamp_line(s: dict) -> str:
    """One Markdown paragraph saying what produced a result file."""
    commit = (s.get("commit") or "unknown")[:10]
    dirty = " with uncommitted changes" if s.get("dirty") else ""
    m = s.get("machine", {})
    return (f"`{s.get('command', '?')}` at commit {commit}{dirty}, {s.get('date', '?')}, on {m.get('description', '?')}; "
            f"jax {m.get('jax', '?')} on devices {', '.join(m.get('jax_devices') or ['?'])}, numpy {m.get('numpy', '?')}, "
            f"diffeocal {m.get('diffeocal', '?')}; "
            f"load average at the end {m.get('load_average')} (wall-clock times on a shared machine are pessimistic).")


def write_markdown(path: Path, s: dict, body: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(stamp_line(s) + "\n\n" + body.rstrip() + "\n")


def write_result(name: str, out: Path, report: dict, body: str, *, module: str | None = None,
                 argv: list[str] | None = None) -> tuple[Path, Path]:
    """Write ``out/<name>.json`` (``report`` with a ``"stamp"``) and ``out/<name>.md`` (the stamp, then ``body``).

    ``module`` is the benchmark's module name (default ``name``), ``argv`` its arguments (default
    ``sys.argv[1:]``), for the command line in the stamp. Returns the two paths."""
    args = sys.argv[1:] if argv is None else list(argv)
    out = Path(out)
    if "--quick" in args and out.resolve() == RESULTS.resolve():
        raise SystemExit(f"a --quick run does not overwrite the canonical results in {RESULTS}: give --out DIR")
    s = stamp(module or name, args)
    out.mkdir(parents=True, exist_ok=True)
    js, md = out / f"{name}.json", out / f"{name}.md"
    js.write_text(json.dumps({"stamp": s, **report}, indent=1, default=float) + "\n")
    write_markdown(md, s, body)
    print(f"wrote {js} and {md}", flush=True)
    return js, md


def rerender(saved: Path, out: Path, render) -> int:
    """``--render``: rewrite ``out`` (Markdown) from a saved JSON report with ``render(report) -> str``, no
    fitting; the stamp is the saved one (results written before stamps existed get none)."""
    report = json.loads(Path(saved).read_text())
    body = render(report)
    if "stamp" in report:
        write_markdown(out, report["stamp"], body)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(body)
    print(out.read_text())
    return 0
