"""Reading labelled recordings from disk: OTMR folders, CSV manifests and TIFF z-stacks.

`read_dataset` looks at what it is given and returns a `DatasetIndex`: one row
per frame with the file (and page) it lives in, its depth label in um and the
z-scan it belongs to. Nothing is loaded up front; `DatasetIndex.load` reads one
frame on demand. A dataset with problems raises a single `DatasetError` that
lists every problem found, so a user can fix a recording in one pass.
"""

from __future__ import annotations

import os
from pathlib import Path

from microdepth._errors import ConfigError, DatasetError
from microdepth.io._frames import TIFF_SUFFIXES
from microdepth.io._index import DatasetIndex
from microdepth.io._manifest import read_manifest
from microdepth.io._otmr import read_otmr
from microdepth.io._stacks import read_tiff_dataset

_CSV_SUFFIXES = (".csv",)


def read_dataset(
    path: str | os.PathLike[str],
    *,
    z_step_um: float | None = None,
    z0_um: float = 0.0,
) -> DatasetIndex:
    """Read a labelled dataset, detecting its layout from `path`.

    Parameters
    ----------
    path : str or PathLike
        One of

        - a folder in the OTMR layout: frame files (png, jpg, bmp, tif) and
          exactly one ``.txt`` labels file, one line per frame whose last token
          is the depth in um. When the first token of the lines names a frame
          in the folder, lines and frames are paired by name; otherwise by
          order (frames sorted by name, numbers compared as numbers:
          ``img2`` before ``img10``), and the counts must match. In a line
          ``<frame> <scan> <depth>`` a middle token written as a number is
          the frame's scan id and must be an integer (a word there is not
          read). Empty lines, ``#`` comments and one header line of
          words are skipped; commas, quotes and brackets around tokens are
          ignored, so ``('img_001.jpg', 0.893)`` reads too, but a comma
          between two digits is a decimal comma, which is refused (``-1,25``
          is an error, never the scan -1 and the depth 25). Files other than
          frames and the ``.txt`` (``simulation.json``, say) are ignored.
          A folder holding no frames but sub-folders in this layout is read as
          several recordings, one scan id per sub-folder.
        - a ``.csv`` manifest with a header holding at least ``path`` and
          ``depth_um``; paths are relative to the CSV's folder or absolute.
          Optional ``scan`` (integer) and ``page`` (page of a multi-page
          TIFF) columns are used as such; other columns are kept in
          ``extra``.
        - a ``.tif``/``.tiff`` z-stack, one frame per page.

        Every number in these files (depths, scan ids, pages, z metadata)
        must be a plain number as `parse_number` defines it: ``-1.25``,
        ``3``, ``2e-3``; decimal commas, NaN, infinity and the like are
        problems, named with the file and line.
    z_step_um : float, optional
        TIFF stacks only: depth step between consecutive pages. Without it the
        step is read from OME-XML (per-plane ``PositionZ``, else
        ``PhysicalSizeZ``) or ImageJ metadata (``spacing``).
    z0_um : float, optional
        TIFF stacks only: offset added to every page's z, so that page 0 sits
        at `z0_um` when the depths come from a step.

    Returns
    -------
    DatasetIndex

    Raises
    ------
    DatasetError
        Listing every problem found (mismatched counts, unknown or unlabelled
        frames, numbers that are not plain numbers with file, line and why,
        duplicates, missing files or columns, unknown z spacing...).
    ConfigError
        For `z_step_um` or `z0_um` out of range or given for a non-TIFF source.

    Examples
    --------
    >>> index = read_dataset("recordings/robot1")  # doctest: +SKIP
    >>> frame = index.load(0)  # (H, W) float32 in [0, 1]  # doctest: +SKIP
    """
    p = Path(path)
    if not p.exists():
        raise DatasetError(
            p, ["no such file or folder; expected an OTMR folder, a .csv or a .tif stack"]
        )
    suffix = p.suffix.lower()
    is_tiff = p.is_file() and suffix in TIFF_SUFFIXES
    if not is_tiff:
        if z_step_um is not None:
            raise ConfigError(
                f"z_step_um={z_step_um!r} applies only to TIFF z-stacks; {p} is not a .tif/.tiff"
            )
        if z0_um != 0.0:
            raise ConfigError(
                f"z0_um={z0_um!r} applies only to TIFF z-stacks; {p} is not a .tif/.tiff"
            )
    if p.is_dir():
        return read_otmr(p)
    if suffix in _CSV_SUFFIXES:
        return read_manifest(p)
    if is_tiff:
        return read_tiff_dataset(p, z_step_um=z_step_um, z0_um=z0_um)
    raise DatasetError(
        p,
        [
            f"unknown dataset type '{p.suffix or '(no suffix)'}'; expected a folder in the "
            "OTMR layout, a .csv manifest or a .tif/.tiff z-stack"
        ],
    )
