"""Per-step histories written as the run goes, read back in chunks.

The file (``--history PATH.hist``) is a stream of .npy records, one after the
other (numpy's own format, no pickle): first the column names (a string
array, names from shipbase/rows.py), then one float64 array of shape (rows,
columns) per chunk (about a second of steps, written and flushed as the loop
hands it over: :class:`shipbase.rows.RowLog`), and at the end one JSON string
with the run's counters and histograms. Why not Arrow IPC: pyarrow costs each
control process 0.3 s and ~30 MB RSS to import (measured), and a stream of
.npy records is as crash-safe (a killed process leaves every complete chunk,
read back without its counters) and is memory-mapped on reading.

``--history PATH.npz`` still writes the old npz (every column whole, counters
as 0-d arrays): assembled at the end from such a stream, for tools and tests
that read npz; fine for short runs, it loads the run at its end.
"""

from __future__ import annotations

import json
import math
import mmap
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Iterator

import numpy as np

# a History this small (rows) keeps the columns it has read in memory
CACHE_ROWS = 200_000


class HistoryWriter:
    """A RowLog sink writing each chunk to ``path`` as it comes."""

    def __init__(self, path: str | Path, names) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self.names = tuple(names)
        np.save(self._f, np.array(self.names))
        self._f.flush()
        self.rows = 0

    def __call__(self, arr: np.ndarray) -> None:
        np.save(self._f, np.ascontiguousarray(arr, dtype=np.float64))
        self._f.flush()  # a killed process leaves every chunk handed over
        self.rows += len(arr)

    def close(self, meta: Mapping | None = None) -> None:
        if self._f.closed:
            return
        np.save(self._f, np.array(json.dumps(_plain(meta or {}))))
        self._f.close()


def _plain(obj):
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    return obj


class History(Mapping):
    """A history file read lazily: ``h[column]`` is the whole column (float64),
    ``h[counter]`` a counter; :meth:`chunks` yields dicts of columns a few
    thousand rows at a time (memory independent of the run's length)."""

    def __init__(self, path: str | Path, keep=None) -> None:
        self.path = Path(path)
        self._keep = keep  # whatever must live as long as this (a temporary directory)
        size = self.path.stat().st_size
        self.names: tuple[str, ...] = ()
        self.meta: dict = {}
        self._chunks: list[tuple[int, int]] = []  # (byte offset, rows)
        self._mm = None
        self._cache: dict[str, np.ndarray] = {}
        if size == 0:
            return
        with open(self.path, "rb") as f:
            self._mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        with open(self.path, "rb") as f:
            first = True
            while f.tell() < size:
                try:
                    version = np.lib.format.read_magic(f)
                    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                        np.lib.format.read_array_header_2_0
                    shape, fortran, dtype = read(f)
                except (ValueError, EOFError):
                    break  # a record cut short: the process was killed while writing it
                off = f.tell()
                nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                if off + nbytes > size:
                    break
                if dtype.kind == "U":
                    f.seek(off)
                    val = np.frombuffer(f.read(nbytes), dtype=dtype).reshape(shape)
                    if first:
                        self.names = tuple(str(v) for v in val)
                    else:
                        self.meta = json.loads(str(val.reshape(())))
                    first = False
                    continue
                first = False
                if len(shape) == 2 and shape[1] == len(self.names) and dtype == np.float64 and not fortran:
                    self._chunks.append((off, int(shape[0])))
                f.seek(off + nbytes)
        self.index = {n: i for i, n in enumerate(self.names)}

    @property
    def n_rows(self) -> int:
        return sum(n for _, n in self._chunks)

    def _view(self, off: int, n: int) -> np.ndarray:
        return np.ndarray((n, len(self.names)), dtype=np.float64, buffer=self._mm, offset=off)

    def first(self, name: str):
        """The column's first value (None without rows), read from the file alone."""
        if not self._chunks:
            return None
        return float(self._view(*self._chunks[0])[0, self.index[name]])

    def last(self, name: str):
        if not self._chunks:
            return None
        return float(self._view(*self._chunks[-1])[-1, self.index[name]])

    def column(self, name: str) -> np.ndarray:
        if name in self._cache:
            return self._cache[name]
        j = self.index[name]
        if not self._chunks:
            return np.zeros(0)
        col = np.concatenate([self._view(off, n)[:, j] for off, n in self._chunks])
        if self.n_rows <= CACHE_ROWS:
            self._cache[name] = col
        return col

    def chunks(self, rows: int = 20_000, names=None) -> Iterator[dict[str, np.ndarray]]:
        """Dicts of (copied) columns, about ``rows`` rows each, in file order."""
        names = tuple(names) if names is not None else self.names
        idx = [self.index[n] for n in names]
        group: list[np.ndarray] = []
        have = 0
        for off, n in self._chunks:
            group.append(self._view(off, n)[:, idx])
            have += n
            if have >= rows:
                arr = np.concatenate(group)
                yield {nm: arr[:, i].copy() for i, nm in enumerate(names)}
                group, have = [], 0
        if group:
            arr = np.concatenate(group)
            yield {nm: arr[:, i].copy() for i, nm in enumerate(names)}

    def __getitem__(self, key: str):
        if key in self.index:
            return self.column(key)
        v = self.meta[key]
        return np.asarray(v) if isinstance(v, list) else v

    def __iter__(self):
        yield from self.names
        yield from self.meta

    def __len__(self) -> int:
        return len(self.names) + len(self.meta)

    def arrays(self) -> dict:
        """Every column and counter in memory: the npz's content (short runs)."""
        return {k: self[k] for k in self}


def write_npz(path: str | Path, hist: History) -> None:
    """The legacy npz of a history: columns whole, counters as 0-d arrays."""
    out = {}
    for k in hist:
        v = hist[k]
        if isinstance(v, dict):
            continue  # histograms: not in the old format
        out[k] = v
    np.savez(path, **out)


class HistoryOutput:
    """What ``--history PATH`` asks for: a .hist stream, or (PATH.npz) the old npz
    assembled at the end from a stream beside it."""

    def __init__(self, path: str | Path, rows) -> None:
        self.target = Path(path)
        self.npz = self.target.suffix == ".npz"
        stream = self.target.with_name(self.target.name + ".part") if self.npz else self.target
        self.writer = HistoryWriter(stream, rows.schema.names)
        rows.add_sink(self.writer)
        self.rows = rows

    def close(self, meta: Mapping) -> None:
        self.rows.flush()
        self.writer.close(meta)
        if self.npz:
            h = History(self.writer.path)
            write_npz(self.target, h)
            del h
            os.unlink(self.writer.path)


def finite_or_none(x: float):
    return None if x is None or not math.isfinite(x) else float(x)
