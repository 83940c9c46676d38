"""Help formatting shared by the ``fleet`` sub-commands."""

from __future__ import annotations

import argparse

__all__ = ["DefaultsFormatter"]


class DefaultsFormatter(
    argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter
):
    """Shows ``(default: X)`` after an option's help when it has a real default.

    Options whose default is ``None``, ``False`` or empty (not given, a flag, or resolved
    later, e.g. from a preset) show nothing; descriptions and epilogs keep their lines.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or default is None
            or default is False
            or default == []
            or default == ""
            or default is argparse.SUPPRESS
            or not action.option_strings
        ):
            return action.help
        return text + " (default: %(default)s)"
