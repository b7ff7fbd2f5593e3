"""What the command line does to its own process: Ctrl-C handling, BLAS threads, JAX's compilation cache, and
failures as one line. The first part runs before NumPy or JAX load (``diffeocal.cli`` imports this module
first); importing the library itself changes none of this."""

from __future__ import annotations

import os
import sys


class _Interrupt:
    """Ctrl-C raises KeyboardInterrupt and also sets this flag: JAX can swallow the exception in one of its
    callbacks (seen in its garbage-collection hook, ``Exception ignored in _xla_gc_callback``, in the first
    second of a run), and the flag then stops the run at its next progress report, and in any case before it
    writes a file. Installed when this module loads, before the heavy imports, where SIGINT has Python's
    default handler (not where the caller ignores it, as a shell does for background jobs)."""

    seen = False
    armed = False  # raise at once, or only set the flag (during imports: raised inside a native library's
    #                initialization, KeyboardInterrupt aborted the process)

    @classmethod
    def handler(cls, signum, frame):
        again, cls.seen = cls.seen, True
        if cls.armed or again:
            raise KeyboardInterrupt

    @classmethod
    def check(cls):
        """Raise KeyboardInterrupt if Ctrl-C was pressed, even where the first one was swallowed."""
        if cls.seen:
            raise KeyboardInterrupt


def _install_sigint_flag() -> None:
    import signal

    try:
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, _Interrupt.handler)
    except ValueError:  # not the main thread (an embedding application): leave its handling alone
        return
    if sys.unraisablehook is sys.__unraisablehook__:
        sys.unraisablehook = _quiet_swallowed_interrupt


def _quiet_swallowed_interrupt(unraisable) -> None:
    """A Ctrl-C that a callback swallowed is not reported as 'Exception ignored in ...' with a traceback:
    the flag stops the command with its one line instead. Everything else goes to Python's own hook."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and _Interrupt.seen:
        return
    sys.__unraisablehook__(unraisable)


_install_sigint_flag()


# BLAS threads: on a small shared machine OpenBLAS's worker threads spin against each other, and a
# multithreaded Cholesky factorization was measured 33x slower than a single-threaded one on 2 shared
# cores. Unless the user chose a thread count (any of these variables set), use one thread. OpenBLAS reads
# the variable when it loads (after this module's first lines: the package's __init__ loads nothing); where
# NumPy was loaded already (an embedding program), the libraries loaded are limited through threadpoolctl.
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def single_threaded_blas(environ=os.environ) -> bool:
    """Set every variable of :data:`THREAD_VARS` to 1 and limit loaded BLAS libraries to one thread, unless
    the user set any of them. Returns whether it did."""
    if any(k in environ for k in THREAD_VARS):
        return False
    for k in THREAD_VARS:
        environ[k] = "1"
    if "numpy" in sys.modules or "scipy" in sys.modules:
        try:
            from threadpoolctl import threadpool_limits

            threadpool_limits(1, user_api="blas")
        except Exception:  # pragma: no cover  (threadpoolctl missing or a library it cannot handle)
            pass
    return True


single_threaded_blas()

import contextlib  # noqa: E402
import functools  # noqa: E402
from pathlib import Path  # noqa: E402

import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.markup import escape  # noqa: E402

# Tables are wide; when piped (CI logs, files), do not squeeze them to 80 columns.
console = Console(width=None if sys.stdout.isatty() else 150)


err_console = Console(stderr=True, width=None if sys.stderr.isatty() else 150)


@contextlib.contextmanager
def _sigint_flag():
    """A command's lifetime: JAX loads first with Ctrl-C only noted, then a Ctrl-C from before (the imports)
    stops the command at once and later ones raise; the flag is cleared when it ends, so that one process can
    run several commands (tests, notebooks)."""
    import jax  # every command computes; its native initialization must not be interrupted

    _use_compilation_cache(jax)
    _Interrupt.armed = True
    try:
        yield
    finally:
        _Interrupt.seen = _Interrupt.armed = False


class _Options:
    """Options of the command line as a whole (``diffeocal --no-cache COMMAND``)."""

    cache = True


CACHE_MAX_BYTES = 1 << 30  # JAX evicts the least recently used entries beyond this


def compilation_cache_dir(environ=os.environ) -> Path | None:
    """Where compiled XLA programs are kept between runs: ``$DIFFEOCAL_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/diffeocal/jax`` (``~/.cache/diffeocal/jax``); None where ``DIFFEOCAL_NO_CACHE`` is set."""
    if environ.get("DIFFEOCAL_NO_CACHE"):
        return None
    if environ.get("DIFFEOCAL_CACHE_DIR"):
        return Path(environ["DIFFEOCAL_CACHE_DIR"])
    return Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "diffeocal" / "jax"


def _use_compilation_cache(jax) -> None:
    """JAX's persistent compilation cache in a per-user folder (private: JAX trusts what the cache holds): each
    command compiles the same programs again otherwise (predict of 100 postures with a saved TIAGo model: 2.8 s
    against 5.1 s, benchmarks/startup.py). Where the folder cannot be made, commands compile as before."""
    path = compilation_cache_dir() if _Options.cache else None
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # predict's programs compile in < 1 s
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)


def _fail(message: str, code: int = 2):
    # soft_wrap: one line, however long (scripts grep it; a terminal wraps it anyway)
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _os_message(e: OSError) -> str:
    where = f"{e.filename}: " if e.filename else ""
    return f"{where}{e.strerror or e}"


# typer's own exits and usage errors pass through (typer vendors click: find its ClickException by name)
_CLI_SIGNALS = (typer.Exit, typer.Abort) + tuple(c for c in typer.BadParameter.__mro__
                                                if c.__name__ == "ClickException")


def _friendly_errors(fn):
    """Every failure is one red line on stderr and exit status 2, never a traceback: the library's input
    errors as they are, operating-system errors with the file, anything else as an internal error
    (``DIFFEOCAL_DEBUG=1`` re-raises it). Ctrl-C is one line and exit status 130; outputs are written only
    at the end and atomically, so an interrupted or failed run leaves existing files as they were."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from diffeocal.io.atomic import OutputPathError
        from diffeocal.io.data import DataFileError
        from diffeocal.io.modelfile import ModelFileError
        from diffeocal.robots import RobotSpecError

        with _sigint_flag():
            try:
                _Interrupt.check()  # a Ctrl-C during the imports, swallowed there
                return fn(*args, **kwargs)
            except _CLI_SIGNALS:
                raise
            except KeyboardInterrupt:
                err_console.print("[bold red]interrupted[/]: stopped before writing; existing files are as they "
                                  "were", highlight=False, soft_wrap=True)
                raise typer.Exit(130)
            except (DataFileError, ModelFileError, RobotSpecError, OutputPathError, ValueError, NotImplementedError,
                    FloatingPointError) as e:
                _fail(str(e))
            except MemoryError:
                _fail("out of memory: the problem is too large for this machine (see the memory estimate above); "
                      "use fewer measurements or a method without kernel matrices (parametric)")
            except OSError as e:
                _fail(_os_message(e))
            except Exception as e:  # a bug: say so in one line, keep the traceback for those who ask
                if os.environ.get("DIFFEOCAL_DEBUG"):
                    raise
                from diffeocal.io.files import one_line

                if "RESOURCE_EXHAUSTED" in str(e):
                    _fail(f"out of memory in XLA ({one_line(e)}): use fewer measurements or a method without "
                          f"kernel matrices (parametric)")
                _fail(f"internal error ({type(e).__name__}: {one_line(e, 300)}). This is a bug in diffeocal; please "
                      f"report it with the command line. DIFFEOCAL_DEBUG=1 shows the traceback")

    return wrapper
