"""Files: atomic writes, checked reads of `.npz` files, and a lock on an output folder.

* `atomic_write(path, write)`: `write(tmp)` writes a temporary file with a unique name in the same folder,
  which then replaces `path` in one step (`os.replace`): a reader never sees half a file, and two writers never
  share a temporary name.
* `read_npz(path, required=(), what="file")`: the arrays of an `.npz` file as a dict; a missing, empty,
  truncated or corrupt file, or one without the `required` fields, raises `FileFormatError` naming the file and
  what is wrong.
* `FolderLock(folder)`: `with FolderLock(out): ...` refuses (`FolderLockedError`) while another live process
  holds the folder; a lock left by a process that died is taken over.
"""

import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["FileFormatError", "CheckpointError", "FolderLockedError", "atomic_write", "atomic_write_text", "save_npz",
           "read_npz", "write_checkpoint", "read_checkpoint_file", "FolderLock"]


class FileFormatError(ValueError):
    """A file that cannot be read as what it should be (missing, empty, truncated, corrupt, incomplete)."""


class CheckpointError(FileFormatError):
    """A checkpoint that cannot be resumed: unreadable, of another format, or of another run."""


class FolderLockedError(RuntimeError):
    """Another live process is writing into the same output folder."""


def atomic_write(path, write, suffix=None):
    """Call write(tmp_path) on a temporary file beside `path`, then move it onto `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def atomic_write_text(path, text):
    """Write a text file atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def save_npz(path, fields):
    """np.savez `fields` to `path` atomically (the name is kept as given: no '.npz' is appended)."""
    def write(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **fields)
    return atomic_write(path, write, suffix=".npz")


def read_npz(path, required=(), what="file"):
    """The arrays of the .npz file at `path` (dict), checked; FileFormatError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"{what} {str(path)!r} does not exist")
    if path.stat().st_size == 0:
        raise FileFormatError(f"{what} {str(path)!r} is empty (0 bytes)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise FileFormatError(f"{what} {str(path)!r} is not a readable .npz file (truncated or corrupt?): "
                              f"{exc}") from None
    missing = [k for k in required if k not in data]
    if missing:
        raise FileFormatError(f"{what} {str(path)!r} lacks the field(s) {missing}")
    return data


def write_checkpoint(path, format_name, signature, rng, progress, history, fields):
    """Write a checkpoint atomically: its format name, the run's signature (JSON), the random state, the progress
    counters (a float vector), the history (columns) and the caller's own `fields` (prefixed names)."""
    out = {"format": np.array(format_name), "signature": np.array(json.dumps(signature, sort_keys=True)),
           "rng_state": np.array(json.dumps(rng.bit_generator.state)), "progress": np.asarray(progress, float)}
    out.update({f"history:{k}": np.asarray(v, float) for k, v in history.items()})
    out.update(fields)
    return save_npz(path, out)


def read_checkpoint_file(path, format_name, signature=None):
    """A checkpoint written by `write_checkpoint`, checked: (its fields, the stored signature, the history as lists,
    the random state, the progress list). CheckpointError naming the file when it is unreadable, of another format,
    or — if `signature` is given — of another run (the differing entries named)."""
    where = f"checkpoint {str(path)!r}"
    try:
        data = read_npz(path, required=("format", "signature", "progress", "rng_state"), what="checkpoint")
    except FileFormatError as exc:
        raise CheckpointError(f"cannot resume: {exc}") from None
    if str(data["format"]) != format_name:
        raise CheckpointError(f"cannot resume: {where} has format {str(data['format'])!r}, this pinvi writes "
                              f"{format_name!r}")
    try:
        stored = json.loads(str(data["signature"]))
        rng_state = json.loads(str(data["rng_state"]))
    except ValueError:
        raise CheckpointError(f"cannot resume: {where} has an unreadable signature or random state") from None
    if signature is not None:
        mine = json.loads(json.dumps(signature, sort_keys=True))
        diff = [k for k in sorted(set(stored) | set(mine)) if stored.get(k) != mine.get(k)]
        if diff:
            what = "; ".join(f"{k}: {stored.get(k)!r} in the checkpoint, {mine.get(k)!r} in this run" for k in diff)
            raise CheckpointError(f"cannot resume: {where} belongs to another run ({what}); remove it, choose "
                                  "another output folder, or rerun with the same settings")
    history = {k[8:]: v.tolist() for k, v in data.items() if k.startswith("history:")}
    return data, stored, history, rng_state, data["progress"].tolist()


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class FolderLock:
    """An exclusive lock on an output folder: the file `.pinvi.lock` holding the owner's pid."""

    NAME = ".pinvi.lock"

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / self.NAME
        self.taken_over = None

    def acquire(self):
        self.folder.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    owner = json.loads(self.path.read_text() or "{}").get("pid")
                except (OSError, ValueError):
                    owner = None
                if isinstance(owner, int) and owner != os.getpid() and _alive(owner):
                    raise FolderLockedError(f"another pinvi run (pid {owner}) is writing to {str(self.folder)!r}; "
                                            f"wait for it to finish, or choose another output folder") from None
                self.taken_over = owner                    # stale: its process is gone
                try:
                    self.path.unlink()
                except FileNotFoundError:
                    pass
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps({"pid": os.getpid()}))
            return self
        raise FolderLockedError(f"could not lock {str(self.folder)!r}")

    def release(self):
        try:
            if json.loads(self.path.read_text() or "{}").get("pid") == os.getpid():
                self.path.unlink()
        except (OSError, ValueError):
            pass

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False
