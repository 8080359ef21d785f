"""Atomic text outputs (tables, CSV, JSON, GeoJSON, KML): temp file beside the target, then rename."""

from __future__ import annotations

import contextlib
import errno
import functools
import os
import secrets
import shutil
import signal
import stat
import tempfile
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO

from tdoa_cli.errors import OutputError

#: Temporary outputs not yet committed or removed (paths). A signal that stops the command can
#: arrive between creating one and entering the ``with`` block that owns it; the command line
#: removes what is left here when it stops (:func:`remove_temporaries`).
_LIVE_TEMPORARIES: set[str] = set()


def track_temporary(path: str) -> None:
    """Note a temporary output just created (see :data:`_LIVE_TEMPORARIES`)."""
    _LIVE_TEMPORARIES.add(str(path))


def untrack_temporary(path: str) -> None:
    """Forget a temporary output that was committed or removed."""
    _LIVE_TEMPORARIES.discard(str(path))


def create_temporary(folder: str | os.PathLike[str], suffix: str) -> tuple[int, str]:
    """Create an exclusive temporary output ``.tdoa-XXXX<suffix>`` in ``folder``.

    It is noted as live *before* it exists: a signal that stops the command at any moment between
    leaves nothing behind (:func:`remove_temporaries`), which ``tempfile.mkstemp`` cannot promise
    (its name is known only once it returns). Mode 0600, as mkstemp; raises OSError.
    """
    for _ in range(100):
        path = os.path.join(os.fspath(folder), f".tdoa-{secrets.token_hex(6)}{suffix}")
        track_temporary(path)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600)
        except FileExistsError:
            untrack_temporary(path)
            continue
        except OSError:  # nothing was created
            untrack_temporary(path)
            raise
        except BaseException:
            # a signal handled as os.open returns: the file may exist, and it is ours (O_EXCL)
            with contextlib.suppress(OSError):
                os.unlink(path)
            untrack_temporary(path)
            raise
        return fd, os.path.abspath(path)
    raise FileExistsError(f"no free temporary name in {os.fspath(folder)!r}")


#: Output folders this command created and has not finished (``export --format tables``): a
#: stopped or failed command removes them again when they are still empty.
_LIVE_FOLDERS: list[str] = []


def make_output_folder(folder: str | os.PathLike[str]) -> bool:
    """Create ``folder`` unless it exists; return True when this call created it.

    It is noted as live before it exists (as :func:`create_temporary` does), so a signal that
    stops the command leaves no empty folder behind (:func:`remove_temporaries`); call
    :func:`finish_output_folder` once its contents are committed. Raises OSError.
    """
    path = os.path.abspath(os.fspath(folder))
    if os.path.isdir(path):
        return False
    _LIVE_FOLDERS.append(path)
    try:
        Path(path).mkdir()
    except FileExistsError:
        _LIVE_FOLDERS.remove(path)
        return False
    except BaseException:
        _LIVE_FOLDERS.remove(path)
        raise
    return True


def finish_output_folder(folder: str | os.PathLike[str], *, remove: bool) -> None:
    """Forget a folder of :func:`make_output_folder`; with ``remove``, remove it if still empty."""
    path = os.path.abspath(os.fspath(folder))
    if path in _LIVE_FOLDERS:
        _LIVE_FOLDERS.remove(path)
        if remove:
            with contextlib.suppress(OSError):  # not empty: someone else put a file there
                os.rmdir(path)


def remove_temporaries() -> None:
    """Remove every temporary output still noted (a stopped command).

    Committed ones are gone from their temporary path already, so nothing but leftovers is
    touched. Then the output folders this command created, when empty.
    """
    for p in list(_LIVE_TEMPORARIES):
        with contextlib.suppress(OSError):
            os.unlink(p)
    _LIVE_TEMPORARIES.clear()
    for d in reversed(_LIVE_FOLDERS):
        with contextlib.suppress(OSError):
            os.rmdir(d)
    _LIVE_FOLDERS.clear()


def set_new_file_mode(tmp: str | os.PathLike[str], target: str | os.PathLike[str]) -> None:
    """Give a temporary output the mode of the file it replaces, or the umask's default.

    mkstemp creates 0600 files.
    """
    try:
        mode = os.stat(target).st_mode & 0o7777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    with contextlib.suppress(OSError):
        os.chmod(tmp, mode)


#: (st_dev, st_ino) of every file this process read as an input of the current command: an
#: output must never replace one (only ``denoise`` rewrites its input, through ``OutputLog``).
_INPUTS: set[tuple[int, int]] = set()


def note_input(st: os.stat_result) -> None:
    """Remember that the file with this ``stat`` is an input of the running command."""
    _INPUTS.add((st.st_dev, st.st_ino))


def forget_inputs() -> None:
    """Start a new command: no file is an input yet (the CLI calls this for every command)."""
    _INPUTS.clear()
    _ABSENT_OUTPUTS.clear()


#: Output paths found absent by the command's start-up check (without ``--force``): a file there
#: at commit time was created while the command ran, and the finished result is kept beside it.
_ABSENT_OUTPUTS: set[str] = set()


def note_output_absent(target: str) -> None:
    """Remember that ``target`` did not exist when the command started (its start-up check).

    :func:`atomic_text` then writes the result even when a file appeared there meanwhile, and
    keeps it as ``NAME.kept-PID.EXT`` instead of refusing late and losing the work.
    """
    if not os.path.lexists(target):
        _ABSENT_OUTPUTS.add(os.path.abspath(target))


def appeared_during_run(target: str) -> bool:
    """Return True when ``target`` exists now but was absent at the start-up check."""
    return os.path.abspath(target) in _ABSENT_OUTPUTS and os.path.lexists(target)


def _lstat(target: str) -> os.stat_result | None:
    try:
        return os.lstat(target)
    except FileNotFoundError:
        return None
    except OSError as err:
        raise OutputError(f"{target}: cannot inspect the output ({err.strerror})") from err


def is_stream_link(target: str) -> bool:
    """Return True for a symbolic link to a pipe or character device.

    Such as ``/dev/fd/N`` of ``>(cmd)`` or ``/dev/stdout``: writing into it replaces nothing, so it is written to directly (no
    ``--force`` needed).
    """
    if not os.path.islink(target):
        return False
    try:
        st = os.stat(target)
    except OSError:
        return False
    return stat.S_ISFIFO(st.st_mode) or stat.S_ISCHR(st.st_mode)


def check_target(target: str, *, force: bool, may_be_input: bool = False) -> bool:
    """Refuse an output path tdoa must not replace.

    Returns True when it is a device or FIFO that is written to directly (never renamed over).

    Refused: a symbolic link (tdoa neither follows nor replaces links: the link could point
    anywhere) unless it leads to a pipe or character device (``>(cmd)``, ``/dev/stdout``), a folder, a socket, one of this command's inputs (unless ``may_be_input``), and
    an existing file without ``force``.
    """
    st = _lstat(target)
    if st is None:
        return False
    if stat.S_ISLNK(st.st_mode) and is_stream_link(target):
        return True  # -o >(cmd), /dev/stdout: a link to a pipe or terminal, written into
    if stat.S_ISLNK(st.st_mode):
        raise OutputError(
            f"{target}: is a symbolic link; tdoa does not write through links: give the path "
            "it points to"
        )
    if stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{target}: is a folder; give a file name")
    if stat.S_ISSOCK(st.st_mode):
        raise OutputError(f"{target}: is a socket; give a file name")
    if not force:
        raise OutputError(f"{target}: already exists; use --force to overwrite it")
    if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) or stat.S_ISFIFO(st.st_mode):
        return True
    if not may_be_input and (st.st_dev, st.st_ino) in _INPUTS:
        raise OutputError(
            f"{target}: is this command's input; write the output to another file (only "
            "denoise rewrites its input, when given no -o)"
        )
    return False


def same_file(a: os.stat_result, b: os.stat_result) -> bool:
    """Return True for the same file, unchanged: device, inode, size and modification time agree."""
    return (a.st_dev, a.st_ino, a.st_size, a.st_mtime_ns) == (
        b.st_dev,
        b.st_ino,
        b.st_size,
        b.st_mtime_ns,
    )


def keep_result(tmp: str | os.PathLike[str], target: str) -> str:
    """Give a finished temporary output a visible name beside ``target`` and return it.

    The name is ``NAME.kept-PID.EXT``, never replacing anything: the result stays reachable when
    it could not be committed.
    """
    p = Path(target)
    for n in range(100):
        extra = f"-{n}" if n else ""
        kept = str(p.with_name(f"{p.stem}.kept-{os.getpid()}{extra}{p.suffix}"))
        try:
            os.link(tmp, kept)
        except FileExistsError:
            continue
        except OSError:
            if os.path.lexists(kept):
                continue
            os.rename(tmp, kept)  # no hard links here: the name was free a moment ago
            return kept
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        return kept
    return str(tmp)


_RENAME_NOREPLACE = 1


@functools.cache
def _load_renameat2() -> Any:
    """Glibc's ``renameat2`` through ctypes, or None (not Linux/glibc)."""
    try:
        import ctypes

        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


def rename_noreplace(src: str | os.PathLike[str], dst: str) -> None:
    """Move ``src`` to ``dst`` atomically unless ``dst`` exists (FileExistsError).

    ``renameat2(RENAME_NOREPLACE)`` on Linux, else ``link`` + ``unlink``.
    """
    fn = _load_renameat2()
    if fn:
        import ctypes

        at_fdcwd = -100
        rc = fn(at_fdcwd, os.fsencode(src), at_fdcwd, os.fsencode(dst), _RENAME_NOREPLACE)
        if rc == 0:
            return
        err = ctypes.get_errno()
        if err == errno.EEXIST:
            raise FileExistsError(err, os.strerror(err), dst)
        if err not in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
            raise OSError(err, os.strerror(err), dst)
    os.link(src, dst)
    os.unlink(src)


def commit_file(
    tmp: str | os.PathLike[str],
    target: str,
    *,
    force: bool,
    expect: os.stat_result | None = None,
    may_be_input: bool = False,
) -> None:
    """Put the finished temporary file ``tmp`` at ``target``, checking again at this moment.

    ``expect`` (in-place rewriting) is the stat of the input that was read: the target must
    still be that file, unchanged. Without ``force`` the target must still not exist (no-clobber
    rename). When the result cannot be committed it is kept under a visible name and the
    :class:`OutputError` says where.
    """
    st = _lstat(target)
    if expect is not None:
        if st is None or not same_file(st, expect):
            kept = keep_result(tmp, target)
            raise OutputError(
                f"{target}: changed on disk while this command ran (replaced or modified by "
                f"another program); not replaced, the result is in {kept}"
            )
        os.replace(tmp, target)
        return
    if st is not None and force:
        try:
            if check_target(target, force=True, may_be_input=may_be_input):
                raise OutputError(f"{target}: became a device or FIFO while this command ran")
        except OutputError as err:
            kept = keep_result(tmp, target)
            raise OutputError(f"{err}; not replaced, the result is in {kept}") from None
        os.replace(tmp, target)
        return
    try:
        if force:
            os.replace(tmp, target)
        else:
            rename_noreplace(tmp, target)
    except FileExistsError:
        kept = keep_result(tmp, target)
        raise OutputError(
            f"{target}: was created by another program while this command ran; not "
            f"overwritten (use --force to overwrite), the result is in {kept}"
        ) from None


#: the signals that stop a command (the command line turns each into a clean stop)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def stop_signals_blocked() -> Iterator[None]:
    """Hold SIGINT, SIGTERM and SIGHUP pending for the block; they are acted on after it.

    Used around a commit of several files, so that no stop lands between two renames. Only in
    the main thread (where Python runs signal handlers) and where ``pthread_sigmask`` exists.
    """
    if not hasattr(signal, "pthread_sigmask") or (
        threading.current_thread() is not threading.main_thread()
    ):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _backup_name(target: str) -> str | None:
    """Hard-link an existing ``target`` to a hidden name beside it; return that name or None."""
    if not os.path.lexists(target):
        return None
    folder = os.path.dirname(os.path.abspath(target))
    for _ in range(100):
        path = os.path.join(folder, f".tdoa-{secrets.token_hex(6)}.old")
        try:
            os.link(target, path, follow_symlinks=False)
        except FileExistsError:
            continue
        except OSError:  # no hard links here: the set is committed without a way back
            return None
        return path
    raise FileExistsError(f"no free temporary name in {folder!r}")


def commit_set(
    moves: Sequence[tuple[str, str]], *, force: bool, remove: Sequence[str] = ()
) -> None:
    """Put several finished temporaries at their targets as one unit: all of them, or none.

    ``moves`` are ``(temporary, target)`` pairs; ``remove`` are targets of the set that the new
    set does not have (deleted, ``force`` only). The renames run with the stop signals blocked
    (:func:`stop_signals_blocked`): a signal is acted on after the whole set is in place. Without
    ``force`` every target must still be absent (no-replace renames); a file that appeared at one
    of them while the command ran rolls the set back, every result is kept beside its target as
    ``NAME.kept-PID.EXT`` and the :class:`OutputError` names them. With ``force`` the old files
    are linked to hidden backups first, so any failure puts every old file back. A failure
    leaves the temporaries at their temporary paths (the caller removes them).
    """
    done: list[tuple[str | None, str, str | None]] = []  # (temporary, target, backup)
    with stop_signals_blocked():
        try:
            for tgt in remove:
                if not force and os.path.lexists(tgt):
                    raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), tgt)
            for tmp, tgt in moves:
                if force:
                    backup = _backup_name(tgt)
                    done.append((tmp, tgt, backup))
                    os.replace(tmp, tgt)
                else:
                    rename_noreplace(tmp, tgt)
                    done.append((tmp, tgt, None))
            for tgt in remove:
                if os.path.lexists(tgt):
                    done.append((None, tgt, _backup_name(tgt)))
                    os.unlink(tgt)
        except BaseException as exc:
            for d_tmp, d_tgt, d_backup in reversed(done):
                with contextlib.suppress(OSError):
                    if d_tmp is not None and not os.path.lexists(d_tmp):
                        os.rename(d_tgt, d_tmp)  # the new file back to its temporary path
                    if d_backup is not None:
                        os.replace(d_backup, d_tgt)  # the old file back at its place
            if isinstance(exc, FileExistsError):
                kept = [keep_result(tmp, tgt) for tmp, tgt in moves if os.path.lexists(tmp)]
                clash = exc.filename if isinstance(exc.filename, str) else moves[0][1]
                raise OutputError(
                    f"{clash}: was created by another program while this command ran; not "
                    f"overwritten and no file of the set committed (use --force to overwrite), "
                    f"the results are in {', '.join(kept)}"
                ) from None
            raise
        for _, _, backup in done:
            if backup is not None:
                with contextlib.suppress(OSError):
                    os.unlink(backup)


def copy_into(tmp: str | os.PathLike[str], target: str) -> None:
    """Write the finished ``tmp`` into the device or FIFO ``target`` (never renamed over)."""
    fd = os.open(target, os.O_WRONLY | os.O_NOCTTY)
    with open(tmp, "rb") as src, os.fdopen(fd, "wb") as dst:
        shutil.copyfileobj(src, dst, 1 << 20)
    os.unlink(tmp)


def write_failed(name: str, err: OSError) -> OutputError:
    """Return the one-line error of a failed write to the output ``name``.

    Disk full, file size limit, I/O error.
    """
    return OutputError(f"{name}: write failed ({err.strerror or err})")


class GuardedWriter:
    """A file object whose write errors are :class:`OutputError` naming the output.

    Write errors (``ENOSPC``, ``EFBIG`` from ``ulimit -f``, ``EIO``) are not bare ``OSError`` (a broken pipe stays a
    :class:`BrokenPipeError`: the consumer went away). Everything else is delegated.
    """

    def __init__(self, file: Any, name: str) -> None:
        self._file = file
        self._name = name

    def _guard(self, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except BrokenPipeError:
            raise
        except OSError as err:
            raise write_failed(self._name, err) from err

    def write(self, data: Any) -> Any:
        """Write ``data``, guarded."""
        return self._guard(self._file.write, data)

    def writelines(self, lines: Any) -> None:
        """Write ``lines``, guarded."""
        self._guard(self._file.writelines, lines)

    def flush(self) -> None:
        """Flush, guarded."""
        self._guard(self._file.flush)

    def close(self) -> None:
        """Close, guarded."""
        self._guard(self._file.close)

    def __enter__(self) -> GuardedWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()
        else:  # already failing: close without a second error
            with contextlib.suppress(OSError):
                self._file.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)


@contextlib.contextmanager
def atomic_text(target: str, *, force: bool = False, binary: bool = False) -> Iterator[TextIO]:
    """Open ``target`` for writing through a temporary file that replaces it only on success.

    A device or FIFO is written to directly; see :func:`check_target`, :func:`commit_file`).
    Without ``force`` an existing target is refused at once, unless it appeared after the
    command's start-up check (:func:`note_output_absent`): then the result is written and kept
    beside it (the no-clobber commit fails and says where).
    """
    p = Path(target)
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(
            f"{target}: folder {str(folder)!r} does not exist; create it or choose another path"
        )
    late = not force and appeared_during_run(target)
    special = False if late else check_target(target, force=force)
    if special:  # a pipe or device (maybe /dev/fd/N): the result is spooled in the temp folder
        folder = Path(tempfile.gettempdir())
    try:
        fd, tmp = create_temporary(folder, ".part")
    except OSError as err:
        raise OutputError(f"{target}: cannot write in {str(folder)!r} ({err.strerror})") from err
    if not special:
        set_new_file_mode(tmp, target)
    ok = False
    try:
        fh: Any = GuardedWriter(
            os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", newline="", encoding="utf-8"),
            target,
        )
        with fh:
            yield fh
        try:
            if special:
                copy_into(tmp, target)
            else:
                commit_file(tmp, target, force=force)
        except (OutputError, BrokenPipeError):
            raise
        except OSError as err:
            raise write_failed(target, err) from err
        ok = True
    finally:
        if not ok:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        untrack_temporary(tmp)


#: image file extension -> matplotlib savefig format (the format always follows the file's name)
IMAGE_FORMATS: dict[str, str] = {
    ".png": "png",
    ".svg": "svg",
    ".pdf": "pdf",
    ".jpg": "jpeg",
    ".jpeg": "jpeg",
}


def image_format(path: str, flag: str = "-o") -> str:
    """Return the savefig format of the image file ``path``, from its extension.

    Raises
    ------
    ConfigError
        Any other extension (one line, naming ``flag``).
    """
    from tdoa_cli.errors import ConfigError

    fmt = IMAGE_FORMATS.get(Path(path).suffix.lower())
    if fmt is None:
        raise ConfigError(
            f"{flag} {path}: the extension must be one of {', '.join(IMAGE_FORMATS)} "
            "(the image format follows the file name)"
        )
    return fmt
