"""How karnet's `--help` reads: the classic look of Typer's own docs, on the Typer this project pins.

Typer 0.29's rich help labels every parameter with its Python type, so a flag reads `<bool>`, a dataset
argument `<str>`, and a required argument stands in braces in the usage line (`{root}`); a docstring
keeps its source line breaks, so a sentence breaks wherever the source wrapped it. `App` is
`typer.Typer` with karnet's classes as the defaults of its groups and commands, which show:

- a flag without a type column (`--resume` and its help, nothing between);
- a default described in words (`show_default="10, or none with --max-steps"`, for the options that
  default to None so that `--resume` can fill them) as `[default: 10, or none with --max-steps]`, like a
  value (Typer would put it in parentheses);
- an argument by its metavar where it has one (`DIR`, `DIR|URL`) and in capitals otherwise, in the
  Usage line too: `Usage: karnet dataset card [OPTIONS] DIR`;
- each paragraph of a command's help as one line that the terminal wraps (a paragraph starting with
  `\\b` keeps its lines, as in Click).

An unknown option suggests only a close match: Click's own suggestion runs difflib over the names with
their dashes (`--bogus` is 0.67 like `--out`, above difflib's 0.6); `close_options` compares the names
without them, at 0.7 (`--epoch` -> `--epochs`, `--bogus` -> nothing).
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterable
from typing import Any

import typer
from typer._click.core import Context, Parameter  # Typer vendors click: its classes live here
from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption
from typer.models import CommandFunctionType

SUGGESTION_CUTOFF = 0.7  # difflib ratio of two option names without their dashes


class _Option(TyperOption):
    """An option whose default described in words reads like a value."""

    def _get_default_string(self, *, ctx: Context, show_default_is_str: bool, default_value: Any) -> str:
        if show_default_is_str:
            return str(self.show_default)
        return super()._get_default_string(
            ctx=ctx, show_default_is_str=show_default_is_str, default_value=default_value
        )


class _Flag(_Option):
    """A flag: its switch says what it takes, so no type column."""

    def display_type_rich(self, ctx: Context) -> str | None:
        return None


class _Argument(TyperArgument):
    """An argument shown by its metavar (or its name in capitals), never by `<str>` or in braces."""

    def display_type_rich(self, ctx: Context) -> str | None:
        return None if self.metavar is not None else super().display_type_rich(ctx)

    def _usage_display_name(self) -> str:
        name = self.metavar or str(self.name).upper()
        name = name if self.required else f"[{name}]"
        return name if self.nargs == 1 else f"{name}..."


def _classic(param: Parameter) -> None:
    """Give a parameter the presentation above (its parsing is untouched: the classes add no state)."""
    if type(param) is TyperOption:
        param.__class__ = _Flag if param.is_flag else _Option
    elif type(param) is TyperArgument:
        param.__class__ = _Argument


def paragraphs(text: str | None) -> str | None:
    """Each paragraph of a help text on one line; a paragraph that starts with `\\b` kept as written."""
    if text is None:
        return None
    parts = text.split("\n\n")
    return "\n\n".join(p if p.lstrip().startswith("\b") else " ".join(p.split()) for p in parts)


class _ClassicHelp:
    """What HelpCommand and HelpGroup share: the help text in paragraphs and classic option metavars."""

    help: str | None
    params: list[Any]

    def _read_well(self) -> None:
        self.help = paragraphs(self.help)
        for param in self.params:
            _classic(param)

    def get_help_option(self, ctx: Context) -> TyperOption | None:
        option = super().get_help_option(ctx)  # type: ignore[misc]
        if option is not None:
            _classic(option)
        return option  # type: ignore[no-any-return]


class HelpCommand(_ClassicHelp, TyperCommand):
    """A command whose help reads as Typer's docs do (see the module docstring)."""

    def __init__(self, name: str | None, **settings: Any) -> None:
        super().__init__(name, **settings)
        self._read_well()


class HelpGroup(_ClassicHelp, TyperGroup):
    """A command group whose help reads as Typer's docs do (see the module docstring)."""

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        self._read_well()


class App(typer.Typer):
    """`typer.Typer` whose groups are `HelpGroup`s and whose commands are `HelpCommand`s by default."""

    def __init__(self, **settings: Any) -> None:
        settings.setdefault("cls", HelpGroup)
        super().__init__(**settings)

    def command(
        self, name: str | None = None, **settings: Any
    ) -> Callable[[CommandFunctionType], CommandFunctionType]:
        if settings.get("cls") is None:
            settings["cls"] = HelpCommand
        return super().command(name, **settings)


def close_options(typed: str, ctx: Context | None) -> list[str]:
    """The long options of `ctx`'s command within a typo of `typed` (see the module docstring)."""
    if ctx is None:
        return []
    names = [*ctx.help_option_names, *_long_options(ctx.command.get_params(ctx))]
    bare = {name.lstrip("-"): name for name in names if name.startswith("--")}
    matches = difflib.get_close_matches(typed.lstrip("-"), list(bare), n=3, cutoff=SUGGESTION_CUTOFF)
    return [bare[m] for m in matches]


def _long_options(params: Iterable[Parameter]) -> Iterable[str]:
    for param in params:
        yield from (*param.opts, *param.secondary_opts)
