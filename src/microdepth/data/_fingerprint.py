"""A short fingerprint of a dataset on disk, so a run can tell its frames from regenerated ones."""

from __future__ import annotations

import hashlib
import os

from microdepth.io import DatasetIndex


def dataset_fingerprint(index: DatasetIndex) -> str:
    """A 16-hex-digit SHA-256 digest of what each frame of ``index`` is, in index order.

    Per frame: its file name relative to the dataset (the folder, or the
    folder of a CSV manifest or TIFF stack), the file's size in bytes, its
    page, scan id and depth label. The pixels are not read, so this costs one
    ``stat`` per file; a regenerated dataset gives another fingerprint unless
    every file keeps its name, size and label. The order counts: a split
    stores positions in this order.
    """
    base = index.source if index.source.is_dir() else index.source.parent
    digest = hashlib.sha256()
    sizes: dict[str, int] = {}
    for path, page, scan, depth in zip(
        index.paths, index.page, index.scan, index.depth_um, strict=True
    ):
        key = str(path)
        if key not in sizes:  # the pages of one TIFF stack share one stat
            sizes[key] = os.stat(path).st_size
        name = os.path.relpath(path, base).replace(os.sep, "/")
        line = f"{name}\t{sizes[key]}\t{int(page)}\t{int(scan)}\t{float(depth)!r}\n"
        digest.update(line.encode())
    return digest.hexdigest()[:16]
