"""Reading files a user names: bounded, regular files only, and (for a spec) inside its folder.

Two entry points, one mechanism:

- :func:`read_user_file` — a path written *inside a spec* (``data.file``, later trajectory CSVs),
  resolved against the spec's folder. Absolute paths, ``..`` components and symlinks that leave
  the folder are refused, so a spec cannot make the CLI read (and ``certify submit`` upload)
  ``/etc/shadow`` or ``~/.ssh/id_rsa``. Errors are :class:`SpecError` naming the field.
- :func:`read_bounded_file` — a path given *on the command line* (CERT, ``--key``): any path the
  caller chose, but still a regular file of bounded size.

Both open the file with ``O_NONBLOCK`` (a FIFO opens at once instead of waiting for a writer),
``fstat`` the open descriptor (so the check and the read see the same file) and refuse anything
that is not a regular file (FIFOs, sockets, character and block devices such as ``/dev/zero``,
directories) before reading a byte, then read at most ``max_bytes + 1`` bytes. No message ever
contains a byte of the file: only its name, its kind, its size and the cap.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path, PurePosixPath, PureWindowsPath

from certify.base.errors import CertifyError, FieldProblem, SpecError

__all__ = [
    "MAX_CERTIFICATE_BYTES",
    "MAX_DATA_FILE_BYTES",
    "MAX_JWKS_BYTES",
    "MAX_KEY_BYTES",
    "MAX_SPEC_FILE_BYTES",
    "UserFileError",
    "read_bounded_file",
    "read_user_file",
]

MiB = 1024 * 1024
#: A data file named by a spec (``data.file``): 64 MiB, far above the 5000-point default limit.
MAX_DATA_FILE_BYTES = 64 * MiB
#: The spec file itself (its data may be inline).
MAX_SPEC_FILE_BYTES = 64 * MiB
#: A certificate (DSSE envelope) read by ``certify verify``/``report``/``plot``: the model
#: section of a 5000-point, 6-dimensional certificate is a few MiB.
MAX_CERTIFICATE_BYTES = 32 * MiB
#: A PEM key file (a P-256 key is about 250 bytes).
MAX_KEY_BYTES = 64 * 1024
#: A JWKS file (``GET /keys`` saved): some hundred keys.
MAX_JWKS_BYTES = 1 * MiB

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
)


class UserFileError(CertifyError, ValueError):
    """A file given by the user is refused: missing, unreadable, not a regular file, too large,
    or (for a path inside a spec) outside the spec's folder. ``field`` names what gave it."""

    def __init__(self, field: str, message: str) -> None:
        self.field, self.message = field, message
        super().__init__(f"{field}: {message}")


def _kind(mode: int) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def _size_text(n: int) -> str:
    if n % MiB == 0:
        return f"{n // MiB} MiB"
    return f"{n // 1024} KiB" if n % 1024 == 0 else f"{n} bytes"


def _read_open(fd: int, field: str, name: str, max_bytes: int) -> bytes:
    """Check the open descriptor is a regular file of at most ``max_bytes`` and read it."""
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        raise UserFileError(field, f"{name} is {_kind(st.st_mode)}; give a regular file")
    too_large = (
        f"{name} is larger than the cap of {_size_text(max_bytes)}; give a smaller file "
        "(or fewer points)"
    )
    if st.st_size > max_bytes:
        raise UserFileError(field, too_large)
    chunks: list[bytes] = []
    left = max_bytes + 1  # one byte more tells a file that grew past the cap
    while left > 0:
        chunk = os.read(fd, min(left, MiB))  # a regular file never blocks, O_NONBLOCK or not
        if not chunk:
            break
        chunks.append(chunk)
        left -= len(chunk)
    if left <= 0:
        raise UserFileError(field, too_large)
    return b"".join(chunks)


def _open_flags() -> int:
    return os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)


def _read_path(path: Path, field: str, name: str, max_bytes: int, flags: int) -> bytes:
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise UserFileError(field, f"{name}: no such file") from None
    except IsADirectoryError:
        raise UserFileError(field, f"{name} is a directory; give a regular file") from None
    except OSError as e:
        raise UserFileError(field, f"cannot open {name}: {e.strerror}") from None
    try:
        return _read_open(fd, field, name, max_bytes)
    except OSError as e:
        raise UserFileError(field, f"cannot read {name}: {e.strerror}") from None
    finally:
        os.close(fd)


def read_bounded_file(path: str | Path, field: str, max_bytes: int) -> bytes:
    """The bytes of the regular file ``path`` (a path the user gave directly), at most
    ``max_bytes``. Raises :class:`UserFileError` naming ``field`` otherwise."""
    p = Path(path)
    return _read_path(p, field, str(p), max_bytes, _open_flags())


def _relative_problem(relative: object) -> str | None:
    """Why ``relative`` cannot name a file inside the spec's folder, or None."""
    if not isinstance(relative, str) or not relative.strip():
        return "give the name of a file in the spec's folder, as a non-empty string"
    if "\x00" in relative:
        return "the path contains a NUL character"
    if PurePosixPath(relative).is_absolute() or PureWindowsPath(relative).is_absolute():
        return "an absolute path is refused; give a path relative to the spec's folder"
    if relative.startswith("~"):
        return "'~' is not expanded; give a path relative to the spec's folder"
    if any(part == ".." for part in PurePosixPath(relative.replace("\\", "/")).parts):
        return "'..' is refused; the file must be inside the spec's folder"
    return None


def read_user_file(base_dir: str | Path, relative: object, field: str, max_bytes: int) -> bytes:
    """The bytes of the file ``relative`` names inside ``base_dir`` (the spec's folder).

    Refused with a :class:`SpecError` naming ``field``: a non-string or empty name, an absolute
    path, a ``..`` component, a symlink (anywhere on the way) that resolves outside
    ``base_dir``, a missing or non-regular file, and a file over ``max_bytes``. Symlinks that
    stay inside the folder are followed.
    """
    problem = _relative_problem(relative)
    if problem is not None:
        raise SpecError(FieldProblem(field, problem))
    assert isinstance(relative, str)
    base = Path(base_dir).resolve()
    name = repr(relative)
    target = (base / relative).resolve()  # every symlink on the way resolved
    if target != base and base not in target.parents:
        raise SpecError(
            FieldProblem(
                field,
                f"{name} resolves outside the spec's folder (through a symlink); copy the file "
                "into the folder instead",
            )
        )
    try:
        # O_NOFOLLOW: the resolved path has no symlink left; one swapped in since is refused
        flags = _open_flags() | getattr(os, "O_NOFOLLOW", 0)
        return _read_path(target, field, name, max_bytes, flags)
    except UserFileError as e:
        raise SpecError(FieldProblem(field, e.message)) from None
