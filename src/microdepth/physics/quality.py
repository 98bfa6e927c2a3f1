"""Refusal checks: is a frame fit to steer a robot by, and is a depth inside the trained range?

A depth model answers every frame, including frames it has no business
answering: an empty field of view, two robots (which one did it measure?), a
robot half outside the frame, or a robot farther from focus than any training
frame. `assess_frame` looks at the frame before the model does and returns a
`FrameQuality` whose ``status`` is one of

``ok``
    exactly one robot-sized region, clear of the frame border;
``no_robot``
    nothing stands out of the background (or only specks);
``multiple``
    two or more separated robot-sized regions;
``cut_by_edge``
    the robot reaches a frame border and its centre (of the pixels above the
    Otsu level) is pulled towards that border.

`out_of_range_status` adds ``out_of_range`` for a depth estimate that lies
beyond the depth range the model was trained on by more than its sigma
explains (`range_tail_probability` below a stated tail probability, 1 % by
default).

The regions are found the way `microdepth.physics.grids.localise` finds the robot
(at about 128 px, Gaussian blur, Otsu on the absolute deviation from a
background plane), with one difference: a region extends down to a fixed
multiple of the pixel noise, not down to a fraction of the Otsu level. Out of
focus on the bright side, Otsu picks only the robot's focal spots; grown to a
fraction of that high level each spot stays on its own, and one robot would
read as several. The faint halo joining the spots stands clear of the noise,
so growing to the noise level keeps one robot one region. Two more steps
keep two robots two: the deviation is taken from a background estimated
around the robot (the lamp's smooth unevenness would otherwise rise above
the noise level and join them), and an opening cuts the thin bridges their
outer fringes make far from focus.

Limits, measured on simulated springs (1 um steps over -8..8 um): two
robots with a gap of 1.4 robot widths between them are told apart at every
depth; with 1.2 widths from -7 to +6 um; with 0.7 to 0.8 widths from about
-4 to +6 um. Closer, or farther from focus, their halos merge and the pair
reads as one robot. A robot whose centre stays in the
middle third of the frame while a small part of it leaves the frame reads
as whole. Out of focus some robots show as separate bright spots (the balls
of a dumbbell), which read as ``multiple`` unless ``robot_span_px`` (the
room one robot took in the training frames) says they fit in one robot.

The edge test asks two things: the robot's region reaches a border, and
its centre (of the strong pixels, above the Otsu level) lies in the third of
the frame next to that border. Far from focus the rings of a whole robot
spread past any tight frame (the real OTMR ROIs included), but evenly, with
the centre near the frame's: that is not a cut robot.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from microdepth._errors import ConfigError, FrameError
from microdepth.physics._range import RANGE_TAIL, out_of_range_status, range_tail_probability
from microdepth.physics.threshold import (
    LOCALISATION,
    LocalisationSettings,
    rough_look,
    scale_box,
)

__all__ = [
    "FRAME_STATUSES",
    "RANGE_TAIL",
    "STATUSES",
    "FrameQuality",
    "Region",
    "assess_frame",
    "out_of_range_status",
    "range_tail_probability",
]

#: Statuses `assess_frame` returns.
FRAME_STATUSES = ("ok", "no_robot", "multiple", "cut_by_edge")
#: Every status a depth reading can carry ("error": the frame could not be used at all).
STATUSES = (*FRAME_STATUSES, "out_of_range", "error")


@dataclass(frozen=True)
class Region:
    """One connected region that stands out of the background.

    Attributes
    ----------
    box : (row0, col0, row1, col1)
        Bounding box in frame pixels, half-open.
    area_px : float
        Area in frame pixels.
    area_fraction : float
        Area over the frame's area.
    core_box : (row0, col0, row1, col1)
        Bounding box of the region's strong pixels (above the Otsu level),
        frame pixels, half-open.
    margin_px : int
        Distance from ``box`` to the nearest frame border, frame pixels
        (0: the region reaches the border).
    core_centre : (row, col)
        Centroid of the strong pixels, frame pixels.
    """

    box: tuple[int, int, int, int]
    area_px: float
    area_fraction: float
    core_box: tuple[int, int, int, int]
    margin_px: int
    core_centre: tuple[float, float] = (float("nan"), float("nan"))

    @property
    def touches_edge(self) -> bool:
        return self.margin_px == 0


@dataclass(frozen=True)
class FrameQuality:
    """Verdict of `assess_frame` and its evidence.

    Attributes
    ----------
    status : str
        One of `FRAME_STATUSES`.
    robots : tuple of Region
        The robot-sized regions, largest first (empty for ``no_robot``).
    regions : tuple of Region
        Every region above the minimum area, largest first (``robots`` and
        the smaller ones, such as dust or fringes).
    margin_px : int or None
        Margin of the largest robot to the frame border, frame pixels.
    threshold_dn : float
        Otsu level on the deviation from the background, DN (8-bit scale).
    noise_dn : float
        Robust pixel noise, DN.
    message : str
        One line saying why, for logs and the CLI.
    """

    status: str
    robots: tuple[Region, ...]
    regions: tuple[Region, ...]
    margin_px: int | None
    threshold_dn: float
    noise_dn: float
    message: str

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def box(self) -> tuple[int, int, int, int] | None:
        """Box of the largest robot, or None."""
        return self.robots[0].box if self.robots else None

    @property
    def span_px(self) -> int | None:
        """Longer side of the box holding every robot's strong pixels, frame pixels (None: none).

        On training frames this is the room one robot takes; `assess_frame`'s
        ``robot_span_px`` uses it to keep a robot that shows as separate spots
        one robot.
        """
        if not self.robots:
            return None
        r0, c0, r1, c1 = _union(r.core_box for r in self.robots)
        return max(r1 - r0, c1 - c0)


def _cut_side(
    robot: Region, h: int, w: int, edge_margin_px: int, centre_fraction: float
) -> str | None:
    """The border a robot is cut by, or None.

    Its region reaches the border (within ``edge_margin_px``) and its centre
    lies within ``centre_fraction`` of the frame's extent of that border. A
    whole robot far from focus spreads its rings over a tight frame evenly,
    reaching the borders with its centre near the frame's; a robot cut by a
    border has its centre pulled towards it.
    """
    r0, c0, r1, c1 = robot.box
    row, col = robot.core_centre
    sides = (
        ("top", r0, row / h),
        ("left", c0, col / w),
        ("bottom", h - r1, (h - row) / h),
        ("right", w - c1, (w - col) / w),
    )
    for name, gap, share in sides:
        if gap <= edge_margin_px and share < centre_fraction:
            return name
    return None


def _union(boxes: Iterable[tuple[int, int, int, int]]) -> tuple[int, int, int, int]:
    rows0, cols0, rows1, cols1 = zip(*boxes, strict=True)
    return min(rows0), min(cols0), max(rows1), max(cols1)


def _local_deviation(blurred: np.ndarray, strong: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """|frame - background| with the background estimated around the robot, not across it.

    The background is the frame smoothed over about an eighth of its side
    with the robot's strong pixels (dilated) left out, a normalised
    convolution; where the robot covers the neighbourhood the border-ring
    plane of `deviation_threshold` takes over. A plane leaves the lamp's
    smooth unevenness (a few DN) as deviation, and at three noise levels
    that is enough to join two robots into one region.
    """
    h, w = blurred.shape
    radius = max(1, round(max(h, w) / 16))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    keep = 1.0 - cv2.dilate(strong.astype(np.uint8), disc).astype(np.float32)
    sigma = max(h, w) / 8.0
    num = _wide_blur(blurred * keep, sigma)
    den = _wide_blur(keep, sigma)
    plane_weight = 0.05  # the plane's say where few background pixels are near
    background = (num + plane_weight * plane) / (den + plane_weight)
    deviation: np.ndarray = np.abs(blurred - background)
    return deviation


def _wide_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a float image over ``sigma`` px, on a grid ``sigma / 4`` apart.

    The result is smooth on the scale of sigma, so it is computed on a frame
    shrunk (area averaging) by that factor and brought back by bilinear
    interpolation: several times cheaper than the full kernel of 8 sigma.
    """
    h, w = image.shape
    q = max(1, int(sigma // 4))
    if q == 1 or min(h, w) < 4 * q:
        return np.asarray(cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101))
    small = cv2.resize(image, (w // q, h // q), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / q, borderType=cv2.BORDER_REFLECT_101)
    return np.asarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))


def _regions(
    frame: np.ndarray,
    settings: LocalisationSettings,
    *,
    neck_fraction: float,
    noise_multiple: float,
    min_level_dn: float,
) -> tuple[list[tuple[np.ndarray, np.ndarray]], float, float, bool, int]:
    """Region masks and their strong (Otsu) parts at working size, largest first."""
    thr, f = rough_look(frame, settings)
    close_px = settings.closing_at(f)
    if not thr.significant:
        return [], thr.level, thr.noise, False, f
    strong = thr.mask > 0
    deviation = _local_deviation(thr.blurred.astype(np.float32), strong, thr.plane)
    low = max(noise_multiple * thr.noise, min_level_dn)
    extent: np.ndarray = (deviation >= low).astype(np.uint8)
    if close_px > 1:
        # Closing on a zero-padded copy: closing inside a zero border would
        # erode every region away from the frame's edge.
        r = close_px // 2 + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
        padded = cv2.copyMakeBorder(extent, r, r, r, r, cv2.BORDER_CONSTANT, value=0)
        extent = np.asarray(cv2.morphologyEx(padded, cv2.MORPH_CLOSE, kernel)[r:-r, r:-r])
    # Opening cuts the thin bridges that overlapping outer fringes of two
    # robots make far from focus; one robot's halo is broad and stays whole.
    neck = max(3, round(neck_fraction * max(thr.mask.shape)) | 1)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (neck, neck))
    extent = np.asarray(cv2.morphologyEx(extent, cv2.MORPH_OPEN, disc))
    # Keep only the low-level regions that hold a pixel above the Otsu level:
    # shading and dust reach the noise level, but not the robot's contrast.
    joined = np.asarray(extent | strong.astype(np.uint8), np.uint8)
    n, labels = cv2.connectedComponents(joined, connectivity=8)
    seeded = np.zeros(n, bool)
    seeded[np.asarray(labels, np.intp)[strong]] = True
    seeded[0] = False
    out = [(labels == lab, (labels == lab) & strong) for lab in np.flatnonzero(seeded)]
    out.sort(key=lambda item: -int(item[0].sum()))
    return out, thr.level, thr.noise, True, f


def _frame_regions(
    found: Sequence[tuple[np.ndarray, np.ndarray]],
    f: int,
    shape: tuple[int, int],
    min_area_fraction: float,
) -> tuple[Region, ...]:
    """The `Region` of each (mask, strong-pixel core) pair of the working frame.

    ``f`` (an integer factor) is the working frame's pixel in frame pixels and ``shape`` the
    frame's (H, W); boxes, areas, margins and centres are in frame pixels.
    Regions under ``min_area_fraction`` of the frame are left out; the
    order of ``found`` (largest first) is kept.
    """
    h, w = shape

    def bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
        c0, r0, bw, bh = cv2.boundingRect(mask)  # of the non-zero pixels
        return scale_box((r0, c0, r0 + bh, c0 + bw), f, mask.shape, (h, w))

    def region(mask: np.ndarray, core: np.ndarray, area: float) -> Region:
        core_box = bbox(core)
        box = bbox(mask)
        margin = max(0, min(box[0], box[1], h - box[2], w - box[3]))
        m = cv2.moments(core, binaryImage=True)  # centroid of the strong pixels
        centre = ((m["m01"] / m["m00"] + 0.5) * f, (m["m10"] / m["m00"] + 0.5) * f)
        return Region(box, area, area / (h * w), core_box, margin, centre)

    masks = [(m.view(np.uint8), c.view(np.uint8)) for m, c in found]
    areas = [float(cv2.countNonZero(m)) * f * f for m, _ in masks]  # frame pixels
    return tuple(
        region(m, c, area)
        for (m, c), area in zip(masks, areas, strict=True)
        if area >= min_area_fraction * h * w
    )


def assess_frame(
    frame: np.ndarray,
    *,
    min_area_fraction: float = LOCALISATION.min_area_fraction,
    robot_fraction: float = 0.25,
    edge_margin_px: int = 0,
    noise_multiple: float = 3.0,
    min_level_dn: float = 2.0,
    blur_sigma: float = LOCALISATION.blur_sigma,
    close_px: int = LOCALISATION.close_px,
    neck_fraction: float = 0.07,
    working_size: int = LOCALISATION.working_size,
    robot_span_px: float | None = None,
    centre_fraction: float = 0.35,
    source: object = "frame",
) -> FrameQuality:
    """Decide whether one frame shows exactly one whole robot.

    Parameters
    ----------
    frame : (H, W) float in [0, 1] or uint8
        One gray frame (`microdepth.io.read_frame` gives this form).
    min_area_fraction : float
        Regions smaller than this fraction of the frame are ignored (dust,
        noise); with none left the status is ``no_robot``. The same floor as
        `microdepth.physics.grids.localise`.
    robot_fraction : float
        A region counts as robot-sized when its area is at least this
        fraction of the largest region's; two or more robot-sized regions
        give ``multiple``.
    edge_margin_px : int
        The largest robot is ``cut_by_edge`` when its region lies this close
        to a frame border or closer, frame pixels (0: only when it reaches
        the border), ...
    centre_fraction : float
        ... and the centroid of its strong pixels (above the Otsu level)
        lies within this fraction of the frame's height (width) of that
        border. Far from focus a whole, centred robot's rings reach every
        border of a tight frame; its centre stays near the frame's.
    noise_multiple, min_level_dn : float
        A region extends over pixels whose deviation from the background is
        at least ``max(noise_multiple * noise, min_level_dn)`` DN.
    blur_sigma, close_px, working_size
        As in `microdepth.physics.grids.localise`: blur (px), closing side (px; two
        regions closer than about this are one), working frame side; the
        defaults, with ``min_area_fraction``'s, are those of
        `microdepth.physics.threshold.LOCALISATION`.
    robot_span_px : float, optional
        The most room one robot takes, frame pixels (from training frames,
        `FrameQuality.span_px`). Out of focus some robots show as separate
        bright spots (the two balls of a dumbbell); robot-sized regions whose
        strong pixels all fit in a box of this side are one robot, not
        ``multiple``. None: every separated robot-sized region counts.
    neck_fraction : float
        Side of the opening that cuts thin bridges between regions, as a
        fraction of the frame's longer side: two robots whose faint outer
        fringes touch over a neck narrower than this stay two.
    source : str
        Name used in error messages.

    Returns
    -------
    FrameQuality

    Raises
    ------
    FrameError
        For an array that is not one (H, W) frame.

    Notes
    -----
    The checks run in the order ``no_robot``, ``multiple``, ``cut_by_edge``:
    with two robots, one of them cut by the edge, the frame is ``multiple``.
    Regions are "separated" when the morphological closing does not join
    them, that is when they lie more than about ``close_px`` apart.

    Examples
    --------
    >>> assess_frame(np.full((64, 64), 0.3, np.float32)).status
    'no_robot'
    """
    arr = np.asarray(frame)
    if arr.ndim != 2:
        raise FrameError(source, f"expected one (H, W) gray frame, got shape {arr.shape}")
    _check_options(robot_fraction, edge_margin_px, centre_fraction)
    settings = LocalisationSettings(blur_sigma, close_px, min_area_fraction, working_size)
    h, w = arr.shape
    found, level, noise, significant, f = _regions(
        arr,
        settings,
        neck_fraction=neck_fraction,
        noise_multiple=noise_multiple,
        min_level_dn=min_level_dn,
    )
    regions = _frame_regions(found, f, (h, w), settings.min_area_fraction)
    if not significant or not regions:
        why = (
            f"nothing stands out of the background (Otsu level {level:.1f} DN, "
            f"noise {noise:.2f} DN)"
            if not significant
            else f"no region covers {settings.min_area_fraction:.2%} of the frame"
        )
        return FrameQuality("no_robot", (), regions, None, level, noise, why)
    largest = regions[0].area_px
    robots = tuple(r for r in regions if r.area_px >= robot_fraction * largest)
    if len(robots) >= 2:
        core = _union(r.core_box for r in robots)
        span = max(core[2] - core[0], core[3] - core[1])
        if robot_span_px is None or span > robot_span_px:
            boxes = ", ".join(str(r.box) for r in robots)
            why = f"{len(robots)} robot-sized regions at {boxes}"
            if robot_span_px is not None:
                why += f", {span} px across (one robot: at most {robot_span_px:.0f} px)"
            return FrameQuality("multiple", robots, regions, robots[0].margin_px, level, noise, why)
        robots = (_one_robot(robots, (h, w)),)  # one robot seen as several spots
    main = robots[0]
    side = _cut_side(main, h, w, edge_margin_px, centre_fraction)
    if side is not None:
        why = (
            f"the robot {main.box} reaches the {side} border of the frame, its centre "
            f"({main.core_centre[0]:.0f}, {main.core_centre[1]:.0f}) off-centre towards it"
        )
        return FrameQuality("cut_by_edge", robots, regions, main.margin_px, level, noise, why)
    why = f"one robot at {main.box}, {main.margin_px} px from the border"
    return FrameQuality("ok", robots, regions, main.margin_px, level, noise, why)


def _check_options(robot_fraction: float, edge_margin_px: int, centre_fraction: float) -> None:
    """`assess_frame`'s own options, each in its range, or a `ConfigError` naming it."""
    if not 0.0 < robot_fraction <= 1.0:
        raise ConfigError(f"robot_fraction: expected a fraction in (0, 1], got {robot_fraction}")
    if edge_margin_px < 0:
        raise ConfigError(f"edge_margin_px: expected >= 0 pixels, got {edge_margin_px}")
    if not 0.0 <= centre_fraction <= 0.5:
        raise ConfigError(
            f"centre_fraction: expected a fraction in [0, 0.5], got {centre_fraction}"
        )


def _one_robot(robots: Sequence[Region], shape: tuple[int, int]) -> Region:
    """Robot-sized regions that make one robot, as one `Region` of a frame of ``shape``.

    Its box and core box hold the parts', its area is their sum, its margin
    is the box's to the frame border, and its centre is the parts' strong
    pixel centres weighted by their areas: the whole robot is judged at the
    edge.
    """
    h, w = shape
    whole = _union(r.box for r in robots)
    margin = max(0, min(whole[0], whole[1], h - whole[2], w - whole[3]))
    total = sum(r.area_px for r in robots)
    centre = (
        sum(r.core_centre[0] * r.area_px for r in robots) / total,
        sum(r.core_centre[1] * r.area_px for r in robots) / total,
    )
    core = _union(r.core_box for r in robots)
    return Region(whole, total, sum(r.area_fraction for r in robots), core, margin, centre)
