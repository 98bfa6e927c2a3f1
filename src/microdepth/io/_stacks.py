"""Reading TIFF z-stacks as datasets: one frame per page, depths from a step or the metadata."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from microdepth._errors import ConfigError, DatasetError
from microdepth.io._index import DatasetIndex, Problems

#: Factors from a length unit, as OME and ImageJ spell it, to micrometres.
_UNIT_TO_UM = {
    "um": 1.0,
    "µm": 1.0,
    "μm": 1.0,
    "\\u00b5m": 1.0,
    "micron": 1.0,
    "microns": 1.0,
    "micrometer": 1.0,
    "micrometre": 1.0,
    "nm": 1e-3,
    "nanometer": 1e-3,
    "nanometre": 1e-3,
    "mm": 1e3,
    "millimeter": 1e3,
    "millimetre": 1e3,
    "cm": 1e4,
    "m": 1e6,
}


def read_tiff_dataset(path: Path, *, z_step_um: float | None, z0_um: float) -> DatasetIndex:
    """A TIFF z-stack as a dataset: page k at ``z0_um`` + its z from the step or metadata."""
    if z_step_um is not None and (not math.isfinite(z_step_um) or z_step_um == 0.0):
        raise ConfigError(f"z_step_um={z_step_um!r}: expected a finite, non-zero step in um")
    if not math.isfinite(z0_um):
        raise ConfigError(f"z0_um={z0_um!r}: expected a finite offset in um")
    problems = Problems()
    try:
        with tifffile.TiffFile(path) as tif:
            n_pages = len(tif.pages)
            shapes = [tuple(page.shape) for page in tif.pages]
            ome_xml = tif.ome_metadata if tif.is_ome else None
            imagej = tif.imagej_metadata if tif.is_imagej else None
    except Exception as exc:
        raise DatasetError(path, [f"unreadable TIFF ({exc})"]) from None
    if n_pages == 0:
        raise DatasetError(path, ["TIFF file holds no image"])
    distinct = sorted(set(shapes))
    if len(distinct) > 1:
        problems.add(
            "shape",
            f"pages differ in shape ({', '.join(str(s) for s in distinct)}); a z-stack needs "
            "one frame size on every page",
        )
    z_rel: np.ndarray | None = None
    info: dict[str, Any] = {"pages": n_pages}
    n_before = len(problems)
    meta_z, meta_from = _z_from_metadata(ome_xml, imagej, n_pages, problems)
    metadata_ok = len(problems) == n_before
    if z_step_um is not None:
        z_rel = z_step_um * np.arange(n_pages, dtype=np.float64)
        info.update(z_from="z_step_um", z_step_um=float(z_step_um))
    elif meta_z is not None:
        z_rel = meta_z
        info.update(z_from=meta_from)
        if n_pages > 1:
            info.update(z_step_um=float(np.median(np.diff(meta_z))))
    elif n_pages == 1:
        z_rel = np.zeros(1)
        info.update(z_from="single page")
    elif metadata_ok:
        problems.add(
            "z step",
            f"the z spacing of its {n_pages} pages is unknown: no OME PhysicalSizeZ or "
            "PositionZ and no ImageJ spacing in the file; give the step between pages with "
            "--z-step (z_step_um=...)",
        )
    problems.raise_if_any(path)
    assert z_rel is not None
    info["z0_um"] = float(z0_um)
    return DatasetIndex(
        paths=(path,) * n_pages,
        page=np.arange(n_pages),
        depth_um=z0_um + z_rel,
        scan=np.zeros(n_pages, np.int64),
        source=path,
        kind="tiff",
        info=info,
    )


def _z_from_metadata(
    ome_xml: str | None, imagej: dict[str, Any] | None, n_pages: int, problems: Problems
) -> tuple[np.ndarray | None, str]:
    """Page z positions (um, page 0 at 0 unless absolute) and what they came from.

    OME-XML is read first; ImageJ metadata only when the OME-XML says nothing
    about z and has no problems.
    """
    n_before = len(problems)
    if ome_xml:
        z, where = _ome_z(ome_xml, n_pages, problems)
        if z is not None or len(problems) > n_before:
            return z, where
    if imagej:
        return _imagej_z(imagej, n_pages, problems)
    return None, ""


def _unit_factor(unit: str | None, default: str = "um") -> float | None:
    key = (unit or default).strip().lower()
    return _UNIT_TO_UM.get(key) or _UNIT_TO_UM.get(key.replace("\u00b5", "µ"))


def _ome_int(el: ET.Element, name: str, default: str, problems: Problems) -> int | None:
    """An integer attribute of an OME-XML element, or None after adding its problem."""
    return problems.number("metadata", f"OME-XML {name}", el.get(name, default), integer=True)


def _ome_z(ome_xml: str, n_pages: int, problems: Problems) -> tuple[np.ndarray | None, str]:
    try:
        root = ET.fromstring(ome_xml)
    except ET.ParseError as exc:
        problems.add("metadata", f"OME-XML metadata cannot be parsed ({exc})")
        return None, ""
    pixels = next((el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == "Pixels"), None)
    if pixels is None:
        return None, ""
    size_z = _ome_int(pixels, "SizeZ", "1", problems)
    size_t = _ome_int(pixels, "SizeT", "1", problems)
    if size_z is None or size_t is None:
        return None, ""
    if size_z * size_t > 1 and n_pages != size_z:
        problems.add(
            "metadata",
            f"OME-XML describes SizeZ={size_z}, SizeT={size_t}, "
            f"SizeC={pixels.get('SizeC', '1')} over {n_pages} pages; only a single "
            "z-series (one page per z) can be read as a z-stack",
        )
        return None, ""
    planes = _ome_z_planes(pixels, problems)
    if planes is None:
        return None, ""
    if len(planes) == n_pages and all(el.get("PositionZ") is not None for _, el in planes):
        return _ome_positions(planes, problems), "OME PositionZ"
    raw = pixels.get("PhysicalSizeZ")
    if raw is None:
        return None, ""
    step = problems.number("metadata", "OME-XML PhysicalSizeZ", raw)
    factor = _unit_factor(pixels.get("PhysicalSizeZUnit"))
    if step == 0.0:
        problems.add("metadata", f"OME-XML PhysicalSizeZ '{raw}' is zero; expected a z step")
    elif step is not None and factor is None:
        unit = pixels.get("PhysicalSizeZUnit")
        problems.add("metadata", f"OME-XML PhysicalSizeZUnit '{unit}' is not a length unit")
    if step is None or step == 0.0 or factor is None:
        return None, ""
    return step * factor * np.arange(n_pages, dtype=np.float64), "OME PhysicalSizeZ"


def _ome_z_planes(pixels: ET.Element, problems: Problems) -> list[tuple[int, ET.Element]] | None:
    """The (TheZ, Plane) pairs of channel 0 at time 0, in z order; None after problems."""
    n_before = len(problems)
    planes = []
    for el in pixels:
        if el.tag.rsplit("}", 1)[-1] != "Plane":
            continue
        the_c, the_t = _ome_int(el, "TheC", "0", problems), _ome_int(el, "TheT", "0", problems)
        the_z = _ome_int(el, "TheZ", "0", problems)
        if the_c == 0 and the_t == 0 and the_z is not None:
            planes.append((the_z, el))
    return None if len(problems) > n_before else sorted(planes, key=lambda p: p[0])


def _ome_positions(planes: list[tuple[int, ET.Element]], problems: Problems) -> np.ndarray | None:
    """PositionZ of each plane in um, or None after adding the problems found."""
    z = []
    for the_z, el in planes:
        value = problems.number(
            "metadata", f"OME-XML PositionZ of plane {the_z}", el.get("PositionZ", "")
        )
        factor = _unit_factor(el.get("PositionZUnit"))
        if factor is None:
            unit = el.get("PositionZUnit")
            problems.add(
                "metadata", f"OME-XML PositionZUnit '{unit}' of plane {the_z} is not a length unit"
            )
        if value is not None and factor is not None:
            z.append(value * factor)
    return np.asarray(z, np.float64) if len(z) == len(planes) else None


def _imagej_z(
    imagej: dict[str, Any], n_pages: int, problems: Problems
) -> tuple[np.ndarray | None, str]:
    # tifffile and ImageJ store a plain (N, H, W) stack as N channels or N
    # slices alike; only a stack with two non-trivial axes is not a z-series
    dims = {}
    for key in ("channels", "slices", "frames"):
        dims[key] = problems.number(
            "metadata", f"ImageJ {key}", str(imagej.get(key, 1)), integer=True
        )
    if any(v is None for v in dims.values()):
        return None, ""
    if sum((v or 0) > 1 for v in dims.values()) > 1:
        problems.add(
            "metadata",
            f"ImageJ hyperstack of {dims['channels']} channel(s) x {dims['slices']} "
            f"slice(s) x {dims['frames']} frame(s); only a single z-series can be read "
            "as a z-stack",
        )
        return None, ""
    if "spacing" not in imagej:
        return None, ""
    step = problems.number("metadata", "ImageJ spacing", str(imagej["spacing"]))
    unit = str(imagej.get("unit", "um"))
    factor = _unit_factor(unit)
    if step == 0.0:
        problems.add("metadata", f"ImageJ spacing '{imagej['spacing']}' is zero; expected a z step")
    elif step is not None and factor is None:
        problems.add(
            "metadata", f"ImageJ unit '{unit}' is not a length unit; spacing cannot be read"
        )
    if step is None or step == 0.0 or factor is None:
        return None, ""
    return step * factor * np.arange(n_pages, dtype=np.float64), "ImageJ spacing"
