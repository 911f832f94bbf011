"""What every command shares: one-line errors, exit codes, signals and rich progress bars.

Exit codes: 0 done, 1 bad input (a KarnetError, one line), 2 usage (a bad option, one line), 130 stopped
by SIGINT (Ctrl-C), 143 stopped by SIGTERM. A stop raises an exception in the command, so every
`finally` of the libraries runs: temporary folders are removed and build workers killed.
"""

from __future__ import annotations

import functools
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import FrameType
from typing import Any, ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

# Typer vendors click; its exception classes are public only through this module.
from typer._click.exceptions import (
    BadParameter,
    ClickException,
    MissingParameter,
    NoArgsIsHelpError,
    NoSuchOption,
    UsageError,
)

from karnet_data.errors import KarnetError

from .help_text import HelpGroup, close_options

P = ParamSpec("P")
R = TypeVar("R")

EXIT_OK, EXIT_BAD_INPUT, EXIT_USAGE, EXIT_SIGINT, EXIT_SIGTERM = 0, 1, 2, 130, 143
STOPPED = "stopped by {signal}; unfinished output was removed"

console = Console(stderr=True)


class Stopped(BaseException):
    """SIGTERM, raised in the main thread; a BaseException so that no `except Exception` swallows it."""


_signalled: list[int] = []  # the stops received while a command runs
_stop_notes: list[Callable[[], str]] = []  # what a stop kept (`stop_note`), said instead of STOPPED


def _raise_stopped(signum: int, frame: FrameType | None) -> None:
    _signalled.append(signum)
    signal.signal(signum, signal.SIG_IGN)  # a second signal must not interrupt the cleanup
    _raise_for(signum)


def _raise_for(signum: int) -> None:
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Stopped(signum)


def check_stopped() -> None:
    """Raise again a stop that was swallowed where it landed.

    Python only prints an exception raised in a finalizer (a multiprocessing proxy's, say), so a signal
    that arrives during garbage collection would otherwise be lost and the build would run on.
    """
    if _signalled:
        _raise_for(_signalled[-1])


@contextmanager
def stops_on_sigterm() -> Iterator[None]:
    """SIGTERM raises `Stopped` and SIGINT KeyboardInterrupt while the block runs, and both are recorded
    so that `check_stopped` (called by the progress bars) raises them again if a library swallowed them."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return
    _signalled.clear()
    previous = {signum: signal.signal(signum, _raise_stopped) for signum in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextmanager
def stop_note(note: Callable[[], str]) -> Iterator[None]:
    """While the block runs, a stop says `note()` (what was kept, how to go on: a training run keeps its
    last checkpoint) instead of "unfinished output was removed"."""
    _stop_notes.append(note)
    yield
    _stop_notes.remove(note)  # on the way out only: a stop reaches `fails_cleanly` with its note still set


def _stopped(signal_name: str) -> str:
    if _stop_notes:
        return f"stopped by {signal_name}; {_stop_notes[-1]()}"
    return STOPPED.format(signal=signal_name)


def fails_cleanly(func: Callable[P, R]) -> Callable[P, R]:
    """A KarnetError becomes one line on stderr and exit code 1; SIGINT/SIGTERM one line and 130/143.

    Anything else is a real bug and keeps its traceback.
    """

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        notes = list(_stop_notes)
        try:
            with stops_on_sigterm():
                return func(*args, **kwargs)
        except KarnetError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except KeyboardInterrupt:
            typer.echo(f"karnet: {_stopped('SIGINT')}", err=True)
            raise typer.Exit(EXIT_SIGINT) from None
        except Stopped:
            typer.echo(f"karnet: {_stopped('SIGTERM')}", err=True)
            raise typer.Exit(EXIT_SIGTERM) from None
        finally:
            _stop_notes[:] = notes  # a note set inside and left by an exception goes with the command

    return wrapper


class OneLineUsageGroup(HelpGroup):
    """The root command group: a usage error is one line and exit 2, not Typer's boxed panel."""

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, windows_expand_args, **extra)
        try:
            code = super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        except NoArgsIsHelpError as err:  # `karnet ingest` alone: its help, as before
            err.show()
            sys.exit(err.exit_code)
        except UsageError as err:
            typer.echo(usage_line(err), err=True)
            sys.exit(EXIT_USAGE)
        except ClickException as err:
            err.show()
            sys.exit(err.exit_code)
        except typer.Abort:
            typer.echo(f"karnet: {STOPPED.format(signal='SIGINT')}", err=True)
            sys.exit(EXIT_SIGINT)
        sys.exit(code if isinstance(code, int) else EXIT_OK)


def usage_line(err: UsageError) -> str:
    """`karnet ingest highway: --episodes must be >= 1, got 0`, naming the command and its --help."""
    command = err.ctx.command_path if err.ctx is not None else "karnet"
    if isinstance(err, NoSuchOption):  # only a close match, never an unrelated one (help_text.py)
        err.possibilities = close_options(err.option_name, err.ctx)
    message = err.format_message()
    if isinstance(err, BadParameter):
        message = _bad_parameter(err)
    text = " ".join(message.split()).rstrip(".")  # one line, whatever the message held
    return f"{command}: {text[:1].lower() + text[1:]} (see `{command} --help`)"


def _bad_parameter(err: BadParameter) -> str:
    if err.param is None or isinstance(err, MissingParameter):
        return err.format_message() if err.param is not None else err.message
    flag = err.param.get_error_hint().split(" / ")[0].strip("'")
    if flag in err.message:  # our own parsers already name the flag: `--view must be ...`
        return err.message
    return _pydantic_message(flag, err.__cause__) or f"{flag}: {err.message}"


BOUNDS = {"greater_than_equal": ">=", "greater_than": ">", "less_than_equal": "<=", "less_than": "<"}


def _pydantic_message(flag: str, cause: BaseException | None) -> str | None:
    """Typer checks `min=`/`max=` and types with pydantic: say the rule and the value given."""
    errors = getattr(cause, "errors", None)
    first: dict[str, Any] = (errors() or [{}])[0] if callable(errors) else {}
    if not first:
        return None
    sign, limits = BOUNDS.get(str(first.get("type"))), first.get("ctx") or {}
    if sign is not None and limits:
        return f"{flag} must be {sign} {next(iter(limits.values()))}, got {first.get('input')}"
    text = str(first.get("msg", "invalid value"))
    return f"{flag}: {text[:1].lower() + text[1:]}, got {first.get('input')!r}"


PLAIN_EVERY = 0.1  # off a terminal: a line per tenth of the work (and at its end)


@contextmanager
def progress_bar(description: str, total: int | None) -> Iterator[Callable[[int, str], None]]:
    """A rich progress bar on a terminal; yields `advance(n, message)`. Off a terminal (a log file, CI)
    plain lines instead, one per tenth of `total` and one at the end, never cut."""
    if not console.is_terminal:
        with _plain_progress(description, total) as advance:
            yield advance
        return
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[message]}"),
    )
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(description, total=total, message="")

        def advance(n: int, message: str = "") -> None:
            check_stopped()  # long work calls this often: a stop that was swallowed surfaces here
            progress.update(task, advance=n, message=message)

        yield advance


@contextmanager
def _plain_progress(description: str, total: int | None) -> Iterator[Callable[[int, str], None]]:
    done, shown = 0, 0
    step = max(1, round((total or 0) * PLAIN_EVERY))

    def advance(n: int, message: str = "") -> None:
        nonlocal done, shown
        check_stopped()
        done += n
        if done - shown >= step or (total is not None and done >= total > shown):
            shown = done
            of = f"/{total}" if total else ""
            print(f"{description}: {done}{of} {message}".rstrip(), file=sys.stderr, flush=True)

    yield advance


# Off a terminal a phase's status line is printed only once it has lasted this long: a command that fails
# at once still says one line, the error.
STATUS_AFTER_S = 2.0


@contextmanager
def status(message: str) -> Iterator[None]:
    """A spinner with `message` while work without a count runs; off a terminal a plain line, once the
    work has lasted STATUS_AFTER_S."""
    if console.is_terminal:
        with console.status(message):
            yield
        return

    def say() -> None:
        print(message, file=sys.stderr, flush=True)

    if STATUS_AFTER_S <= 0:
        say()
    if not 0 < STATUS_AFTER_S < float("inf"):  # at once, or never (the tests' setting)
        yield
        return
    timer = threading.Timer(STATUS_AFTER_S, say)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
