"""Output folders that never cost the user data.

`staged_output(out, overwrite=..., inputs=...)` is how a command writes a folder it may replace: the inputs
are checked first (an `out` that is, contains or lies inside an input is refused), the new content is
written into a temporary sibling, and only a finished write is swapped into place, so a failure or a kill
leaves the old `out` as it was. `refuse_nonempty` is the check for commands that add to a folder.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path


def _real(p: str | Path) -> Path:
    return Path(os.path.realpath(os.path.abspath(p)))


def check_not_overlapping(
    out: str | Path, inputs: Iterable[str | Path], *, flag: str = "--out", input_flag: str = "--data"
) -> None:
    """Refuse an output folder that is, contains or lies inside one of the inputs."""
    o = _real(out)
    for src in inputs:
        s = _real(src)
        if o == s:
            raise ValueError(f"{flag} {out} is the input {input_flag} {src}; choose another folder")
        if s.is_relative_to(o):
            raise ValueError(f"{flag} {out} contains the input {input_flag} {src}; choose another folder")
        if o.is_relative_to(s):
            raise ValueError(f"{flag} {out} lies inside the input {input_flag} {src}; choose another folder")


def check_out_folder(out: str | Path, *, overwrite: bool, flag: str = "--out") -> None:
    """An output must be absent, an empty folder, or (with overwrite) a folder; never a file."""
    out = Path(out)
    if out.is_symlink() and not out.exists():
        raise ValueError(f"{flag} {out} is a dangling symlink")
    if out.exists() and not out.is_dir():
        raise ValueError(f"{flag} {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"{out} is not empty; choose a new folder or pass --overwrite")
    for parent in out.parents:  # the first existing ancestor must be a writable folder
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"{flag} {out}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise PermissionError(f"{flag} {out}: cannot write in {parent} (permission denied)")
            break


@contextlib.contextmanager
def staged_output(
    out: str | Path, *, overwrite: bool, inputs: Iterable[str | Path] = (), flag: str = "--out"
) -> Iterator[Path]:
    """Yield a fresh temporary sibling of `out` to write into; on success it replaces `out`.

    Checked before anything is written: `out` does not overlap `inputs`, is not a file, and is empty
    unless `overwrite`. On an exception the temporary folder is removed and `out` is untouched.
    """
    out = Path(out)
    check_not_overlapping(out, inputs, flag=flag)
    check_out_folder(out, overwrite=overwrite, flag=flag)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    if out.exists():
        os.replace(out, old)  # a kill from here on leaves the old folder beside the new one, never neither
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)
