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
    try:
        while not probe.exists():
            if probe.parent == probe:
                break
            probe = probe.parent
    except PermissionError:  # a folder on the way may not be entered (no x bit): stat of what is in it fails
        return f"{probe} cannot be reached (permission denied)"
    if not probe.is_dir():
        return f"{probe} is not a folder"
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as exc:  # the reason when it tells more than "not writable" (a read-only or full disk)
        why = "" if exc.errno in (errno.ENOENT, errno.EACCES, errno.EPERM) else f" ({exc.strerror or exc})"
        return f"{probe} is not writable{why}"
    return None


def run_folder_problem(rig, runs: Path | None = None, *, option: str | None = None) -> str | None:
    """None if job run folders can be made in ``runs`` (default: the rig's ``[jobs] run_dir``, empty: the
    per-user data folder), else one line naming the folder, why not and how to move it: the rig file's
    ``[jobs] run_dir``, ``XDG_DATA_HOME`` for the per-user default, and the command's ``option`` if it has one.

    Said before a stack starts: an optimizer that cannot make its run root exits at once, and under a
    supervisor it would only be restarted until given up on.
    """
    root = runs if runs is not None else rig.runs_dir(rig.jobs.run_dir)
    why = writable_folder(root)
    if why is None:
        return None
    if runs is not None:
        where, moves = f"{option} {root}", [f"another {option}"]
    elif rig.jobs.run_dir:
        where, moves = f"run folders go to {root} (the rig file's [jobs] run_dir)", ["change [jobs] run_dir"]
    else:
        where = f"run folders go to {root} (the per-user data folder)"
        moves = ["set [jobs] run_dir in the rig file", "set XDG_DATA_HOME (they go to $XDG_DATA_HOME/mannequin/runs)"]
    if option and runs is None:
        moves.append(f"give {option} DIR")
    return f"{where}: {why}; {' or '.join(moves)}"
