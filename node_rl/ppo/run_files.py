"""One way to open the files of a run folder or of compare's ``--out``: every read and write goes through here.

A run folder is something a user may be handed by anyone, so its file names are not trusted to be what they
say. The rules, each with the primitive that keeps it rather than a check of the path beforehand (which a
swap between the check and the open would defeat):

- **Reads** open with ``O_NOFOLLOW | O_NONBLOCK | O_CLOEXEC`` and check the open descriptor with ``fstat``:
  a symbolic link, a FIFO, a device or a folder at a file's name is refused in one line naming it, and
  never blocks (a FIFO opened without ``O_NONBLOCK`` waits for a writer forever). ``lstat`` first, so that a
  device is not even opened. A file larger than its bound is refused before it is read. JSON is parsed with
  Python's own parser; a document nested too deeply for it (``RecursionError``) is the same one-line refusal.
- **Writes** go to a temporary file created in the same folder with ``O_EXCL`` (``tempfile.mkstemp``, which
  also passes ``O_NOFOLLOW``), then ``os.replace`` it over the name: a link at the name is replaced, never
  written through, and a crash leaves the old file whole.
- **The lock** (``open_lock``) is opened with ``O_NOFOLLOW`` and must be a regular file with one link: a
  symbolic or hard link there would make the holder's note overwrite another file.

Only the last component of a path is held to these rules. The run folder itself, and the folders above it,
may be links (a user's ``--run-dir`` on another disk, ``runs -> /scratch/runs``): that is the user's own
choice of where a run lives, not a file the run's contents can point elsewhere. A subfolder the tools make
inside a run (``record/``) is made with ``real_folder``, which refuses a link there.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import IO, Any, Callable, Iterator

from .outcomes import BadRequest

MiB = 1 << 20
# The size bounds: far above what the tools write (a 15M-step run's config.json is 1 KB, its provenance
# 5 KB a dozen resumes on, a grid's bootstrap cache a few MB, an episode-record chunk about 1 MB per
# 4M MuJoCo steps), and small enough that reading one never costs a machine its memory.
JSON_LIMIT = 64 * MiB
TEXT_LIMIT = 256 * MiB  # record chunks (CSV)
CHECKPOINT_LIMIT = 8 * 1024 * MiB  # the largest networks the setting bounds allow, with their Adam state

# mkstemp makes files private (0600); run files get the usual rw-r--r--. Set on the file itself: reading
# the umask means changing it for a moment, which races other threads (TensorBoard's writer) that create files.
FILE_MODE = 0o644

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)  # 0 on Windows, which has no symbolic links to refuse this way
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_BINARY = getattr(os, "O_BINARY", 0)


class FileMissing(BadRequest):
    """The file is not there (a reader that has a default for a missing file catches this one only)."""


def _kind(mode: int) -> str:
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _not_regular(path: Path, mode: int) -> BadRequest:
    return BadRequest(f"{path} is {_kind(mode)}, not a regular file; node-rl reads and writes only regular files "
                      "in a run folder (replace it with the file itself)")


def regular_file_at(path: Path) -> bool:
    """True for a regular file at ``path``, False for nothing there; BadRequest for anything else. For a reader
    that opens the file by its name itself (TensorBoard's), which would follow a link or block on a FIFO."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return False
    except OSError as error:
        raise BadRequest(f"cannot read {path}: {error.strerror or error}") from None
    if not stat.S_ISREG(mode):
        raise _not_regular(path, mode)
    return True


def _open_regular(path: Path, limit: int) -> int:
    """A read-only descriptor of the regular file ``path``, at most ``limit`` bytes; BadRequest otherwise."""
    try:
        before = os.lstat(path)
    except FileNotFoundError:
        raise FileMissing(f"{path} is missing") from None
    except OSError as error:
        raise BadRequest(f"cannot read {path}: {error.strerror or error}") from None
    if not stat.S_ISREG(before.st_mode):
        raise _not_regular(path, before.st_mode)
    try:
        descriptor = os.open(path, os.O_RDONLY | _NOFOLLOW | _NONBLOCK | _CLOEXEC | _BINARY)
    except FileNotFoundError:
        raise FileMissing(f"{path} is missing") from None
    except OSError as error:  # ELOOP: it became a link since the lstat
        raise BadRequest(f"cannot read {path}: {error.strerror or error}") from None
    try:
        opened = os.fstat(descriptor)
        if not stat.S_ISREG(opened.st_mode):
            raise _not_regular(path, opened.st_mode)
        if opened.st_size > limit:
            raise BadRequest(f"{path} is {opened.st_size / MiB:,.1f} MiB, more than the {limit / MiB:,.0f} MiB a "
                             "file of its kind may hold; it is not one node-rl wrote")
    except BaseException:
        os.close(descriptor)
        raise
    return descriptor


@contextlib.contextmanager
def opened(path: Path, limit: int) -> Iterator[IO[bytes]]:
    """The regular file ``path`` open for binary reading (for readers that take a stream: torch.load, NumPy)."""
    with os.fdopen(_open_regular(Path(path), limit), "rb") as stream:
        yield stream


def read_bytes(path: Path, limit: int) -> bytes:
    path = Path(path)
    with opened(path, limit) as stream:
        data = stream.read(limit + 1)
    if len(data) > limit:  # it grew after the fstat
        raise BadRequest(f"{path} is more than the {limit / MiB:,.0f} MiB a file of its kind may hold")
    return data


JSON_TYPES = {dict: "object", list: "array", str: "string", int: "number", float: "number", bool: "boolean",
              type(None): "null"}


def read_json(path: Path, limit: int = JSON_LIMIT) -> Any:
    """The JSON value in ``path``; BadRequest naming the file for anything that is not JSON text."""
    path = Path(path)
    data = read_bytes(path, limit)
    try:
        return json.loads(data)
    except UnicodeDecodeError as error:
        raise BadRequest(f"{path} is not JSON text (an undecodable byte at offset {error.start})") from None
    except json.JSONDecodeError as error:
        raise BadRequest(f"{path} is not valid JSON ({error.msg}, line {error.lineno} column {error.colno})") from None
    except RecursionError:  # the parser recurses once per level: '[' * 100000 would end the process's stack
        raise BadRequest(f"{path} is nested too deeply to be JSON node-rl wrote") from None
    except ValueError as error:  # a number of more than 4,300 digits, which Python refuses to convert
        raise BadRequest(f"{path} is not JSON node-rl wrote ({' '.join(str(error).split())[:80]})") from None


def read_json_object(path: Path) -> dict:
    """The JSON object in ``path``; BadRequest naming the file for anything else."""
    value = read_json(path)
    if not isinstance(value, dict):
        raise BadRequest(f"{Path(path)} holds a JSON {JSON_TYPES[type(value)]}, not an object")
    return value


def write_atomically(path: Path, write: Callable[[IO], None], mode: str) -> None:
    """Writes ``path`` as ``write(stream)`` writes its temporary file, then renames that over ``path``."""
    path = Path(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, mode) as stream:
            write(stream)
            stream.flush()
            os.fchmod(stream.fileno(), FILE_MODE)
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    """Makes the rename itself durable: until the folder's entry is on disk, a power cut can bring back the
    old file (or none)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:  # a platform whose folders cannot be opened (Windows): the rename is all there is
        return
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def write_text(path: Path, text: str) -> None:
    write_atomically(path, lambda stream: stream.write(text), "w")


def write_bytes(path: Path, data: bytes) -> None:
    write_atomically(path, lambda stream: stream.write(data), "wb")


def write_figure(path: Path, figure, **savefig_options) -> None:
    """A matplotlib figure saved as ``path`` (its format from the suffix), through the same atomic write."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format=Path(path).suffix.lstrip(".") or "png", **savefig_options)
    write_bytes(path, buffer.getvalue())


def real_folder(path: Path) -> Path:
    """``path`` made if missing and checked to be a folder, not a link to one (a subfolder the tools write)."""
    path = Path(path)
    try:
        path.mkdir(exist_ok=True)
        mode = os.lstat(path).st_mode
    except OSError as error:
        raise BadRequest(f"cannot make the folder {path}: {error.strerror or error}") from None
    if not stat.S_ISDIR(mode):
        raise BadRequest(f"{path} is {_kind(mode)}, not a folder; node-rl writes only into real folders in a run "
                         "folder (remove it, and the tools make it again)")
    return path


def check_no_linked_folders(top: Path, folder: Path) -> None:
    """Refuses a link at any folder from ``top`` (exclusive: the user's own choice of place) down to ``folder``,
    which the tools would make and write in: a grid's ``OUT/<env>/<model>/seed-<s>``."""
    current = Path(top)
    for part in Path(folder).relative_to(top).parts:
        current = current / part
        try:
            mode = os.lstat(current).st_mode
        except FileNotFoundError:
            return  # made by the grid, as a real folder
        except OSError as error:
            raise BadRequest(f"cannot read {current}: {error.strerror or error}") from None
        if not stat.S_ISDIR(mode):
            raise BadRequest(f"{current} is {_kind(mode)}, not a folder; a grid writes its runs only into real "
                             "folders under --out (remove it, and the grid makes it again)")


def open_lock(path: Path) -> IO[str]:
    """The lock file ``path`` open for reading and writing, made if missing; never through a link."""
    path = Path(path)
    try:
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT | _NOFOLLOW | _NONBLOCK | _CLOEXEC, FILE_MODE)
    except OSError as error:
        if os.path.islink(path):
            raise BadRequest(f"{path} is a symbolic link; the lock is written, so it must be a regular file "
                             "(remove the link)") from None
        raise BadRequest(f"cannot write the run folder {path.parent}: {error.strerror or error}") from None
    try:
        opened_as = os.fstat(descriptor)
        if not stat.S_ISREG(opened_as.st_mode):
            raise _not_regular(path, opened_as.st_mode)
        if opened_as.st_nlink != 1:  # a hard link: writing the holder's note would write the other name's file
            raise BadRequest(f"{path} has {opened_as.st_nlink} names (hard links); the lock is written, so it "
                             "must be a file of its own (remove it)")
    except BaseException:
        os.close(descriptor)
        raise
    return os.fdopen(descriptor, "r+")
