"""The argument parser every ``ehs-rt`` command is built with: each option's default shown in
its help. A module of its own so that ``ehs-rt ctl`` (ehs_rt/apps/entry.py) can build its
parser without importing the other commands."""

from __future__ import annotations

import argparse


class DefaultsFormatter(argparse.HelpFormatter):
    """Every option's default in its help ("(default: X)"), unless the help already says
    it, or there is none to tell (None, off, an empty list)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (not action.option_strings or default in (None, False, [], argparse.SUPPRESS)
                or "default" in text or "%(default)" in text):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


class Parser(argparse.ArgumentParser):
    """The parser of ``ehs-rt`` and of each subcommand: options shown with their defaults."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)
