"""Opening the project's HDF5 files (``demos.h5``, the feature caches) with errors a user can act on.

h5py reports a truncated or overwritten file as an ``OSError`` such as "Unable to synchronously
open file (file signature not found)", which names neither the file's role nor the step that
rebuilds it. :func:`open_hdf5` turns that into a ``ValueError`` naming the file, what it should
be, what is wrong and how to recover (``rerun``: e.g. "delete it and rerun `eva-lab collect
--run runs/x`"); :func:`damaged` does the same for a read inside an opened file. A file that
cannot be opened at all (missing, no permission) keeps its own ``OSError``, which names the path.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py


def open_hdf5(path: Path, what: str, rerun: str) -> h5py.File:
    """``path`` opened read-only; a ``ValueError`` naming it, ``what`` it should be and ``rerun`` if unreadable."""
    path = Path(path)
    with open(path, "rb"):
        pass  # a missing or unreadable path raises its own OSError, naming the path
    try:
        return h5py.File(path, "r")
    except OSError as err:
        text = " ".join(str(err).split())
        if "unable to lock file" in text:
            raise ValueError(
                f"{path} is in use by another process ({text}); wait for it to finish and run this command again"
            ) from None
        problem = "truncated" if "truncated" in text else "corrupt or not HDF5"
        raise ValueError(
            f"{path} is not a readable HDF5 file ({problem}: {text}); expected {what} -- {rerun}"
        ) from None


@contextmanager
def damaged(path: Path, what: str, rerun: str) -> Iterator[None]:
    """Reads inside the block that fail (``OSError``: a damaged chunk; ``KeyError``: a missing part) name ``path``."""
    try:
        yield
    except (OSError, KeyError) as err:
        text = " ".join(str(err).split())
        raise ValueError(f"{path} is damaged: {what} cannot be read ({text}) -- {rerun}") from None
