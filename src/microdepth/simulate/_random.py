"""Procedural robots and the wide parameter ranges of domain randomisation.

A procedural robot (`random_robot`) is a random tree of two to six nodes
joined by rods: each node after the first hangs off an earlier one, 1.6 to
3.6 um away in a random direction of the image plane (tipped at most
15 degrees out of it); most nodes carry a ball, and one rod in five is
replaced by a helical coil. The tree is centred on its nodes' mean and kept
within ``MAX_SPAN_UM`` across, so it always fits a 256-pixel frame. Every
draw is a new shape, so a network trained on them learns depth from the
optics of balls, rods and coils rather than from one robot's outline.

`WIDE_RANGES` widens `microdepth.simulate.RANGES` to more microscopes than
the lab set-ups the defaults model: dry and oil objectives (NA 0.9 to 1.35),
wider condensers, tilt up to 15 degrees, spherical aberration and
astigmatism up to 0.2 and 0.1 waves, LED spectra centred anywhere in 0.50 to
0.64 um, and a JPEG round trip on half of the scans.
"""

from __future__ import annotations

import math

import numpy as np

from microdepth.simulate._sample import Capsule, Helix, Primitive, Robot, Sphere

__all__ = ["MAX_SPAN_UM", "RANDOM_ROBOT", "WIDE_RANGES", "random_robot"]

#: The robot name that draws a new procedural robot for every scan.
RANDOM_ROBOT = "random"
#: Largest in-plane size of a procedural robot, um.
MAX_SPAN_UM = 10.0

#: Domain-randomisation ranges (uniform unless noted), the keys of `RANGES` and more.
WIDE_RANGES: dict[str, tuple[float, float]] = {
    "rotation_deg": (0.0, 360.0),
    "tilt_deg": (0.0, 15.0),
    "tilt_azimuth_deg": (0.0, 360.0),
    "offset_um": (-1.0, 1.0),
    "scale": (0.85, 1.15),
    "n_particle": (1.47, 1.57),
    "n_medium": (1.330, 1.338),
    "na": (0.90, 1.35),
    "condenser_na": (0.10, 0.60),
    "wavelength_centroid_um": (0.50, 0.64),
    "pixel_um": (0.048, 0.068),
    "defocus_scale": (0.80, 0.95),
    "spherical_waves": (-0.2, 0.2),
    "astig_waves": (0.0, 0.1),
    "astig_angle_deg": (0.0, 180.0),
    "background_dn": (55.0, 110.0),
    "gain_e_per_dn": (2.0, 30.0),  # log-uniform
    "gradient": (0.0, 0.16),
    "drift_um_per_frame": (0.0, 0.015),
    "flicker_std": (0.0, 0.01),
    "jpeg_share": (0.5, 0.5),  # share of scans that get a JPEG round trip
    "jpeg_quality": (70.0, 98.0),
}


def _node_step(rng: np.random.Generator) -> np.ndarray:
    """A random offset of 1.6-3.6 um, in the image plane tipped up to 15 degrees, (3,)."""
    length = rng.uniform(1.6, 3.6)
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    elevation = math.radians(rng.uniform(-15.0, 15.0))
    return length * np.array(
        [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
         math.sin(elevation)]
    )  # fmt: skip


def _tree(rng: np.random.Generator, scale: float) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Node positions (n, 3), um, centred and within `MAX_SPAN_UM`; edges (parent, child)."""
    n = int(rng.integers(2, 7))
    nodes = [np.zeros(3)]
    edges = []
    for child in range(1, n):
        parent = int(rng.integers(0, child))
        nodes.append(nodes[parent] + scale * _node_step(rng))
        edges.append((parent, child))
    pos = np.array(nodes)
    pos -= pos.mean(axis=0)
    span = float(np.max(pos[:, :2].max(axis=0) - pos[:, :2].min(axis=0)))
    room = MAX_SPAN_UM - 2.0 * 1.4 * scale  # the largest ball on either side
    if span > room:
        pos *= room / span
    return pos, edges


def _edge(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, scale: float) -> Primitive:
    """A rod from ``a`` to ``b`` (um), or (probability 0.2) a coil along the nearer image axis."""
    ta, tb = (tuple(float(v) for v in p) for p in (a, b))
    if rng.uniform() < 0.2:
        d = np.abs(b - a)
        axis = int(np.argmax(d[:2]))
        centre = tuple(float(v) for v in 0.5 * (a + b))
        length = max(float(d[axis]), 1.0 * scale)
        coil = rng.uniform(0.5, 1.1) * scale
        return Helix(centre, axis, coil, rng.uniform(0.18, 0.3) * scale,  # type: ignore[arg-type]
                     rng.uniform(0.6, 1.0) * scale, length)  # fmt: skip
    return Capsule(ta, tb, rng.uniform(0.25, 0.6) * scale)  # type: ignore[arg-type]


def random_robot(
    rng: np.random.Generator, *, scale: float = 1.0, n_particle: float = 1.52
) -> Robot:
    """Draw one procedural robot: a tree of balls joined by rods and coils.

    Parameters
    ----------
    rng : numpy Generator
        The draw; the same state gives the same robot.
    scale : float
        Size factor on every length.
    n_particle : float
        Refractive index of the resist.

    Returns
    -------
    Robot
        Named `RANDOM_ROBOT`, with at most `MAX_SPAN_UM` across before the pose.
    """
    pos, edges = _tree(rng, scale)
    prims: list[Primitive] = [_edge(rng, pos[p], pos[c], scale) for p, c in edges]
    for p in pos:
        if rng.uniform() < 0.8:
            prims.append(Sphere(tuple(float(v) for v in p), rng.uniform(0.4, 1.4) * scale))  # type: ignore[arg-type]
    return Robot(RANDOM_ROBOT, tuple(prims), n_particle)
