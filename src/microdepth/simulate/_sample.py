"""The sample: robot geometry as signed distance functions, poses, and occupancy.

A robot is a union of primitives (spheres, capsules, capped cylinders, boxes,
helical tubes), each a signed distance function (SDF) of points in the robot's
body frame, in um. Body-frame axes are ``(row, col, axial)``: ``row`` and
``col`` lie in the image plane (rows downwards, columns rightwards) and
``axial`` runs along the optical axis, in the direction the light travels.

A `Pose` turns the body frame into the sample frame (in-plane rotation, small
tilt); `occupancy_slices` samples the posed robot into anti-aliased
partial-volume slices for multi-slice beam propagation. Robot builders are
registered by name: `create_robot("spring")`, `list_robots()`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from microdepth._errors import ConfigError

__all__ = [
    "Box",
    "Capsule",
    "Cylinder",
    "Helix",
    "Pose",
    "Primitive",
    "Robot",
    "Sphere",
    "create_robot",
    "list_robots",
    "occupancy_slices",
    "register_robot",
]


def _vec(values: tuple[float, float, float]) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def _axis_bounds(
    a_um: tuple[float, float, float], b_um: tuple[float, float, float], radius_um: float
) -> tuple[np.ndarray, np.ndarray]:
    """Box ``(lo, hi)`` around segment a-b grown by ``radius_um``: holds a solid of that axis."""
    a, b = _vec(a_um), _vec(b_um)
    return np.minimum(a, b) - radius_um, np.maximum(a, b) + radius_um


class Primitive(Protocol):
    """A solid given by its signed distance function (negative inside), in um."""

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of ``points`` (..., 3) (row, col, axial) to the surface, (...)."""
        ...

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box ``(lo, hi)``, each (3,), in the body frame."""
        ...


@dataclass(frozen=True)
class Sphere:
    """A ball of radius ``radius_um`` centred at ``center_um``."""

    center_um: tuple[float, float, float]
    radius_um: float

    def sdf(self, points: np.ndarray) -> np.ndarray:
        d = points - _vec(self.center_um).astype(points.dtype)
        return np.sqrt(np.sum(d * d, axis=-1)) - self.radius_um

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        c = _vec(self.center_um)
        return c - self.radius_um, c + self.radius_um


@dataclass(frozen=True)
class Capsule:
    """A rod with hemispherical ends: all points within ``radius_um`` of segment a-b."""

    a_um: tuple[float, float, float]
    b_um: tuple[float, float, float]
    radius_um: float

    def sdf(self, points: np.ndarray) -> np.ndarray:
        a = _vec(self.a_um).astype(points.dtype)
        ab = _vec(self.b_um).astype(points.dtype) - a
        pa = points - a
        t = np.clip((pa @ ab) / float(ab @ ab), 0.0, 1.0)
        d = pa - t[..., None] * ab
        return np.sqrt(np.sum(d * d, axis=-1)) - self.radius_um

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return _axis_bounds(self.a_um, self.b_um, self.radius_um)


@dataclass(frozen=True)
class Cylinder:
    """A capped (flat-ended) cylinder of radius ``radius_um`` with axis a-b."""

    a_um: tuple[float, float, float]
    b_um: tuple[float, float, float]
    radius_um: float

    def sdf(self, points: np.ndarray) -> np.ndarray:
        a = _vec(self.a_um).astype(points.dtype)
        b = _vec(self.b_um).astype(points.dtype)
        length = float(np.linalg.norm(b - a))
        axis = (b - a) / length
        mid = 0.5 * (a + b)
        pm = points - mid
        along = pm @ axis
        radial = np.sqrt(np.maximum(np.sum(pm * pm, axis=-1) - along * along, 0.0))
        d_rad = radial - self.radius_um
        d_ax = np.abs(along) - 0.5 * length
        outside = np.sqrt(np.maximum(d_rad, 0.0) ** 2 + np.maximum(d_ax, 0.0) ** 2)
        return outside + np.minimum(np.maximum(d_rad, d_ax), 0.0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return _axis_bounds(self.a_um, self.b_um, self.radius_um)


@dataclass(frozen=True)
class Box:
    """An axis-aligned (in the body frame) box with edges rounded by ``rounding_um``."""

    center_um: tuple[float, float, float]
    half_size_um: tuple[float, float, float]
    rounding_um: float = 0.0

    def sdf(self, points: np.ndarray) -> np.ndarray:
        inner = _vec(self.half_size_um) - self.rounding_um
        q = np.abs(points - _vec(self.center_um).astype(points.dtype)) - inner.astype(points.dtype)
        outside = np.sqrt(np.sum(np.maximum(q, 0.0) ** 2, axis=-1))
        return outside + np.minimum(np.max(q, axis=-1), 0.0) - self.rounding_um

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        c, h = _vec(self.center_um), _vec(self.half_size_um)
        return c - h, c + h


@dataclass(frozen=True)
class Helix:
    """A helical tube (a spring) wound round the body ``axis`` (0 row, 1 col, 2 axial).

    The centre line has radius ``coil_radius_um`` and advances ``pitch_um`` per
    turn; the wire has radius ``wire_radius_um``; the coil spans
    ``length_um`` centred on ``center_um`` and is cut flat at both ends.

    Notes
    -----
    The distance is the exact distance in the local (radial, axial) half-plane
    to the nearest crossing of the centre line, with the axial offset scaled by
    the cosine of the pitch angle, which is exact to first order in the pitch
    angle (6 degrees for the default spring).
    """

    center_um: tuple[float, float, float]
    axis: int
    coil_radius_um: float
    wire_radius_um: float
    pitch_um: float
    length_um: float
    phase_rad: float = 0.0

    def sdf(self, points: np.ndarray) -> np.ndarray:
        p = points - _vec(self.center_um).astype(points.dtype)
        ax = p[..., self.axis]
        u_idx, v_idx = [i for i in range(3) if i != self.axis]
        u, v = p[..., u_idx], p[..., v_idx]
        radial = np.sqrt(u * u + v * v)
        angle = np.arctan2(v, u) - self.phase_rad
        # axial offset to the nearest pass of the centre line, wrapped to +-pitch/2
        h = ax - self.pitch_um * angle / (2.0 * math.pi)
        h = h - self.pitch_um * np.round(h / self.pitch_um)
        cos_pitch = 1.0 / math.hypot(1.0, self.pitch_um / (2.0 * math.pi * self.coil_radius_um))
        d = np.sqrt((radial - self.coil_radius_um) ** 2 + (h * cos_pitch) ** 2)
        d = d - self.wire_radius_um
        return np.maximum(d, np.abs(ax) - 0.5 * self.length_um)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.coil_radius_um + self.wire_radius_um
        half = np.full(3, r)
        half[self.axis] = 0.5 * self.length_um
        c = _vec(self.center_um)
        return c - half, c + half


@dataclass(frozen=True)
class Robot:
    """A microrobot: a named union of primitives in its body frame, in um.

    Parameters
    ----------
    name : str
        Registry name of the builder that made it.
    primitives : tuple of Primitive
        The solids whose union is the robot.
    n_particle : float
        Refractive index of the polymerised resist (IP-L 780: about 1.52).
    """

    name: str
    primitives: tuple[Primitive, ...]
    n_particle: float = 1.52

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (...,) of body-frame points (..., 3) to the robot's surface."""
        out = self.primitives[0].sdf(points)
        for prim in self.primitives[1:]:
            out = np.minimum(out, prim.sdf(points))
        return out

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Body-frame bounding box ``(lo, hi)``, each (3,), in um."""
        los, his = zip(*(p.bounds() for p in self.primitives), strict=True)
        return np.min(los, axis=0), np.max(his, axis=0)

    def span_um(self) -> float:
        """Largest in-plane extent of the unposed robot (its size across), in um."""
        lo, hi = self.bounds()
        return float(np.max(hi[:2] - lo[:2]))


@dataclass(frozen=True)
class Pose:
    """Where and how the robot sits: in-plane rotation, tilt and lateral offset.

    Parameters
    ----------
    rotation_deg : float
        Rotation about the optical axis (counter-clockwise as displayed).
    tilt_deg : float
        Tilt of the body's axial direction away from the optical axis.
    tilt_azimuth_deg : float
        In-plane direction about which the tilt is made.
    offset_um : (float, float)
        Lateral (row, col) displacement of the body origin from the frame centre.
    """

    rotation_deg: float = 0.0
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    offset_um: tuple[float, float] = (0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """(3, 3) rotation taking body-frame vectors to sample-frame vectors."""
        a = math.radians(self.rotation_deg)
        # with rows pointing down, (row, col) -> (row cos a - col sin a, row sin a + col cos a)
        # turns the picture counter-clockwise
        rot = np.array(
            [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
        )
        t = math.radians(self.tilt_deg)
        b = math.radians(self.tilt_azimuth_deg)
        axis = np.array([math.cos(b), math.sin(b), 0.0])
        k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        tilt = np.eye(3) + math.sin(t) * k + (1.0 - math.cos(t)) * (k @ k)
        return tilt @ rot


# --------------------------------------------------------------------------- registry

RobotBuilder = Callable[..., Robot]
_REGISTRY: dict[str, RobotBuilder] = {}


def register_robot(name: str) -> Callable[[RobotBuilder], RobotBuilder]:
    """Decorator registering a robot builder under ``name`` (a duplicate is an error)."""

    def deco(fn: RobotBuilder) -> RobotBuilder:
        if name in _REGISTRY:
            raise ConfigError(f"robot {name!r} is already registered")
        _REGISTRY[name] = fn
        return fn

    return deco


def list_robots() -> list[str]:
    """Names of the registered robot builders, sorted."""
    return sorted(_REGISTRY)


def create_robot(name: str, *, scale: float = 1.0, n_particle: float = 1.52) -> Robot:
    """Build a registered robot by name.

    Parameters
    ----------
    name : str
        One of `list_robots()`.
    scale : float
        Isotropic size factor applied to every length (1.0 = the nominal design).
    n_particle : float
        Refractive index of the resist.

    Raises
    ------
    ConfigError
        For an unknown name (listing the valid ones) or a non-positive scale.
    """
    if name not in _REGISTRY:
        raise ConfigError(f"unknown robot {name!r}; valid robots: {', '.join(list_robots())}")
    if not (scale > 0 and math.isfinite(scale)):
        raise ConfigError(f"robot scale must be a positive number, got {scale!r}")
    return _REGISTRY[name](scale=scale, n_particle=n_particle)


def _s(scale: float, *values: float) -> tuple[float, float, float]:
    return (values[0] * scale, values[1] * scale, values[2] * scale)


@register_robot("dumbbell")
def _dumbbell(scale: float = 1.0, n_particle: float = 1.52) -> Robot:
    """Two balls R 1.4 at col +-3.0 joined by a rod r 0.55 (span about 8.8 um)."""
    prims: tuple[Primitive, ...] = (
        Sphere(_s(scale, 0, -3.0, 0), 1.4 * scale),
        Sphere(_s(scale, 0, 3.0, 0), 1.4 * scale),
        Capsule(_s(scale, 0, -3.0, 0), _s(scale, 0, 3.0, 0), 0.55 * scale),
    )
    return Robot("dumbbell", prims, n_particle)


@register_robot("cross4")
def _cross4(scale: float = 1.0, n_particle: float = 1.52) -> Robot:
    """A hub ball r 0.9 with four arms r 0.5 out to end balls R 1.3 at 3.2 um (span 9)."""
    prims: list[Primitive] = [Sphere((0.0, 0.0, 0.0), 0.9 * scale)]
    for row, col in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        end = _s(scale, 3.2 * row, 3.2 * col, 0)
        prims.append(Capsule((0.0, 0.0, 0.0), end, 0.5 * scale))
        prims.append(Sphere(end, 1.3 * scale))
    return Robot("cross4", tuple(prims), n_particle)


@register_robot("spring")
def _spring(scale: float = 1.0, n_particle: float = 1.52) -> Robot:
    """Body with a helical spring along the rows plus two balls on linkers along the cols.

    Like OTMR robot 16: a coil (radius 1.1, wire 0.28, pitch 0.75, length 6)
    round a core rod r 0.35 between end discs, and two balls R 1.25 at col
    +-2.9 on linkers r 0.45 (span about 8.3 um across the balls, 6.8 along
    the body).
    """
    half = 3.0
    prims: tuple[Primitive, ...] = (
        Helix((0.0, 0.0, 0.0), 0, 1.1 * scale, 0.28 * scale, 0.75 * scale, 2 * half * scale),
        Cylinder(_s(scale, -half, 0, 0), _s(scale, half, 0, 0), 0.35 * scale),
        Cylinder(_s(scale, -half - 0.4, 0, 0), _s(scale, -half, 0, 0), 1.5 * scale),
        Cylinder(_s(scale, half, 0, 0), _s(scale, half + 0.4, 0, 0), 1.5 * scale),
        Capsule(_s(scale, 0, -2.9, 0), _s(scale, 0, 2.9, 0), 0.45 * scale),
        Sphere(_s(scale, 0, -2.9, 0), 1.25 * scale),
        Sphere(_s(scale, 0, 2.9, 0), 1.25 * scale),
    )
    return Robot("spring", prims, n_particle)


# --------------------------------------------------------------------------- occupancy


@dataclass(frozen=True)
class Slices:
    """A posed robot sampled into partial-volume slices along the optical axis.

    Attributes
    ----------
    occupancy : (n_slices, n_rows, n_cols) float32 ndarray
        Fraction of each voxel filled with resist, in [0, 1], on the lateral
        crop ``rows``/``cols`` of the padded simulation grid.
    row0, col0 : int
        Position of the crop's first voxel on the padded grid.
    dz_um : float
        Slice thickness.
    z_top_um : float
        Axial position of the exit face of the last slice, relative to the
        robot's reference plane (its body origin).
    """

    occupancy: np.ndarray
    row0: int
    col0: int
    dz_um: float
    z_top_um: float
    extra: dict[str, float] = field(default_factory=dict)


def occupancy_slices(
    robot: Robot, pose: Pose, *, grid: int, pixel_um: float, dz_um: float = 0.2
) -> Slices:
    """Sample the posed robot into anti-aliased slices on a ``grid`` x ``grid`` lattice.

    The robot's body origin sits at the grid centre (pixel ``grid // 2``);
    the pose's lateral offset is applied later as an exact Fourier shift.

    Parameters
    ----------
    robot, pose : Robot, Pose
    grid : int
        Side of the padded simulation grid, in pixels.
    pixel_um : float
        Lateral sampling.
    dz_um : float
        Slice thickness (the caller keeps the phase per slice below about 0.6 rad).

    Returns
    -------
    Slices
        Occupancy clip(0.5 - sdf / (2 w), 0, 1) sampled at voxel centres, with
        w half the voxel diagonal, on the lateral bounding box of the robot.

    Raises
    ------
    ConfigError
        When the posed robot does not fit in the grid.
    """
    rot = pose.matrix()
    lo, hi = robot.bounds()
    corners = np.array([[c0, c1, c2] for c0 in (lo[0], hi[0]) for c1 in (lo[1], hi[1])
                        for c2 in (lo[2], hi[2])])  # fmt: skip
    posed = corners @ rot.T
    w = 0.5 * math.sqrt(2.0 * pixel_um**2 + dz_um**2)
    margin = 2.0 * w
    plo, phi = posed.min(axis=0) - margin, posed.max(axis=0) + margin
    centre = grid // 2
    r0 = centre + math.floor(plo[0] / pixel_um)
    r1 = centre + math.ceil(phi[0] / pixel_um) + 1
    c0 = centre + math.floor(plo[1] / pixel_um)
    c1 = centre + math.ceil(phi[1] / pixel_um) + 1
    if r0 < 0 or c0 < 0 or r1 > grid or c1 > grid:
        raise ConfigError(
            f"the posed robot ({(phi[0] - plo[0]):.1f} x {(phi[1] - plo[1]):.1f} um) does not fit "
            f"in a {grid}-pixel grid at {pixel_um} um/pixel; use a larger size or pixel"
        )
    n_slices = max(1, math.ceil((phi[2] - plo[2]) / dz_um))
    z_first = 0.5 * (plo[2] + phi[2]) - 0.5 * n_slices * dz_um
    rows = (np.arange(r0, r1) - centre) * pixel_um
    cols = (np.arange(c0, c1) - centre) * pixel_um
    zs = z_first + (np.arange(n_slices) + 0.5) * dz_um
    # sample-frame points -> body frame: p_body = R^T p_sample, i.e. p_sample @ R
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    occ = np.empty((n_slices, rows.size, cols.size), np.float32)
    for k, z in enumerate(zs):
        pts = np.stack([rr, cc, np.full_like(rr, z)], axis=-1) @ rot
        sdf = robot.sdf(pts.astype(np.float32))
        occ[k] = np.clip(0.5 - sdf / (2.0 * w), 0.0, 1.0)
    return Slices(occ, r0, c0, dz_um, float(z_first + n_slices * dz_um))
