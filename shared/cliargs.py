"""Argument types and checks the ``mannequin`` subcommands share: one line naming the argument, exit 2.

(``shared.cli.main`` rewrites ``--initial -1,0,0,0`` to ``--initial=-1,0,0,0`` before any subcommand
parses, so a negative number reaches these checks.)
"""

from __future__ import annotations

import argparse
import errno
import tempfile
from pathlib import Path

def int_at_least(low: int):
    """argparse type: an integer >= low (``shared.cli.count`` without an upper bound)."""
    from .cli import count

    return count(low)


def pressures(text: str) -> list[float]:
    """argparse type: KPA,KPA,... (finite numbers; limits are checked against the rig afterwards)."""
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected KPA,KPA,... (numbers), got {text!r}") from None
    if not values or any(v != v or v in (float("inf"), float("-inf")) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers KPA,KPA,..., got {text!r}")
    return values


def writable_folder(folder: Path) -> str | None:
    """None if ``folder`` can be created and written, else a sentence saying why not.

    The nearest folder that exists is tried with a real (unnamed, at once removed) file: permission bits
    alone say yes to root everywhere, also on a read-only mount or under /proc, where the write fails.
    """
    probe = Path(folder).expanduser()
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        return f"{probe} is not a folder"
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as exc:  # the reason when it tells more than "not writable" (a read-only or full disk)
        why = "" if exc.errno in (errno.ENOENT, errno.EACCES, errno.EPERM) else f" ({exc.strerror or exc})"
        return f"{probe} is not writable{why}"
    return None
