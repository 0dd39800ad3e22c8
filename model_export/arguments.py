"""argparse types of the training side's commands: what a path or a model spec must be, checked
before any work starts (a mistyped folder is a usage error, not a traceback at the end)."""

import argparse
from pathlib import Path


def output_file(text: str) -> Path:
    """A file to write: its folder must exist (the file itself need not)."""
    path = Path(text)
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"the folder {path.parent} does not exist")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a folder; give a file name")
    return path


def existing_file(text: str) -> Path:
    """A file to read: it must exist."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no file {path}")
    return path


def named_file(text: str, suffix_separator: str = "") -> tuple[str, Path, str]:
    """``NAME=PATH`` (``NAME=PATH<sep>REST`` where ``suffix_separator`` is given: REST split off
    at its last occurrence) -> (NAME, PATH, REST); NAME non-empty and PATH an existing file."""
    name, equals, rest = text.partition("=")
    if not equals or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH, got {text!r} (a row name first)")
    path, tail = rest, ""
    if suffix_separator and suffix_separator in rest:
        path, _, tail = rest.rpartition(suffix_separator)
    return name, existing_file(path), tail
