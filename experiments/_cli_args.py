"""Argument types shared by the scripts in experiments/: a helper module, not a script (the leading underscore
keeps it out of the scripts that the docs tests call with --help).

`named_path("NAME=PATH")` parses the repeatable `--dataset NAME=PATH`, `--reference NAME=RESULTS_JSON` and
`--task ENV=RESULTS_JSON` options: an argparse type, so a malformed value ends with argparse's usage line and
exit status 2 instead of a traceback.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def named_path(metavar: str):
    """An argparse `type=` that splits `NAME=PATH` at its first `=` into (NAME, Path(PATH)); `metavar` names the
    form in the error message (e.g. "ENV=RESULTS_JSON")."""
    def parse(spec: str) -> tuple[str, Path]:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise argparse.ArgumentTypeError(f"expects {metavar}, got {spec!r}")
        return name, Path(path)
    parse.__name__ = metavar  # argparse names the type in "invalid ... value" messages
    return parse
