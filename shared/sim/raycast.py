"""Vectorised ray casting against boxes, vertical cylinders and ellipsoids.

Every function takes one ray origin ``(3,)`` and many unit directions ``(N, 3)`` and returns the distance along
each ray to the first hit in front of the origin, ``inf`` where the ray misses.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_TINY = 1e-12


def inverse_directions(dirs: FloatArray) -> FloatArray:
    """``1 / dirs`` for the slab tests, with components below 1e-12 nudged to +-1e-12.

    A nudged component acts as a ray parallel to that slab: inside the slab its interval spans about +-1e12 m,
    outside it lies about 1e12 m away, so it never decides a hit of a unit direction.
    """
    d = np.asarray(dirs, dtype=np.float64)
    safe = np.where(np.abs(d) < _TINY, np.where(d < 0.0, -_TINY, _TINY), d)
    return np.asarray(1.0 / safe)


def ray_box_entry(
    origin: FloatArray, dirs: FloatArray, lo: FloatArray, hi: FloatArray, inv: FloatArray | None = None
) -> FloatArray:
    """Distance to the first hit of an axis-aligned solid box ``[lo, hi]`` (slab method).

    A ray starting inside the box gets ``inf`` (it does not see its own enclosure's inner side; use
    :func:`ray_box_exit` for that). ``inv`` is :func:`inverse_directions` of ``dirs``, when already at hand.
    """
    inv = inverse_directions(dirs) if inv is None else inv
    t0 = (lo - origin) * inv
    t1 = (hi - origin) * inv
    t_near = np.minimum(t0, t1).max(axis=1)
    t_far = np.maximum(t0, t1).min(axis=1)
    return np.where((t_near <= t_far) & (t_near > 0.0), t_near, np.inf)


def ray_box_exit(
    origin: FloatArray, dirs: FloatArray, lo: FloatArray, hi: FloatArray, inv: FloatArray | None = None
) -> FloatArray:
    """Distance at which a ray starting inside the box ``[lo, hi]`` leaves it (its inner walls)."""
    inv = inverse_directions(dirs) if inv is None else inv
    return np.asarray(np.maximum((lo - origin) * inv, (hi - origin) * inv).min(axis=1))


def box_hit_normal_axis(
    origin: FloatArray, dirs: FloatArray, t: FloatArray, lo: FloatArray, hi: FloatArray
) -> npt.NDArray[np.int64]:
    """Axis (0, 1, 2) of the box face hit at distance ``t`` (the face whose plane is nearest the hit point)."""
    p = origin + dirs * t[:, None]
    gap = np.minimum(np.abs(p - lo), np.abs(p - hi))
    return np.asarray(np.argmin(gap, axis=1))


def ray_vertical_cylinder(
    origin: FloatArray, dirs: FloatArray, centre_xy: FloatArray, radius_m: float, z0_m: float, z1_m: float
) -> FloatArray:
    """Distance to the side wall of a solid vertical cylinder (caps ignored: cylinders span floor to ceiling)."""
    ox, oy = origin[0] - centre_xy[0], origin[1] - centre_xy[1]
    dx, dy = dirs[:, 0], dirs[:, 1]
    a = dx * dx + dy * dy
    b = 2.0 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - radius_m * radius_m
    disc = b * b - 4.0 * a * c
    ok = (disc >= 0.0) & (a > _TINY)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    t = np.where(ok, (-b - sq) / (2.0 * np.where(a > _TINY, a, 1.0)), np.inf)
    z = origin[2] + dirs[:, 2] * t
    hit = ok & (t > 0.0) & (z >= z0_m) & (z <= z1_m)
    return np.where(hit, t, np.inf)


def ray_ellipsoids(
    origin: FloatArray, dirs: FloatArray, centres: FloatArray, scale_rot: FloatArray
) -> tuple[FloatArray, npt.NDArray[np.int64], FloatArray]:
    """First hit of each ray against a set of solid ellipsoids.

    An ellipsoid is the set ``{p : |M (p - c)| <= 1}`` with ``M = diag(1/semi_axes) @ R.T`` (R the ellipsoid's
    orientation).

    Args:
        origin: (3,) ray origin.
        dirs: (N, 3) unit directions.
        centres: (P, 3) ellipsoid centres.
        scale_rot: (P, 3, 3) matrices ``M``.

    Returns:
        ``(t, which, edge)``: (N,) distance (``inf`` on a miss), (N,) index of the ellipsoid hit (-1 on a miss),
        and (N,) closeness of the ray to the silhouette of the ellipsoid hit in [0, 1) (its closest approach to the
        centre in the ellipsoid's unit-sphere coordinates; near 1 = grazing the outline).
    """
    n = len(dirs)
    if n == 0 or len(centres) == 0:
        return np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros(n)
    n_p = len(centres)
    o_loc = np.einsum("pij,pj->pi", scale_rot, origin[None, :] - centres)  # (P, 3)
    # One matrix product for all ellipsoids: d_loc[n, p, i] = sum_j M[p, i, j] d[n, j].
    d_loc = (dirs @ scale_rot.reshape(n_p * 3, 3).T).reshape(n, n_p, 3)
    a = np.einsum("npi,npi->pn", d_loc, d_loc)
    b = np.einsum("npi,pi->pn", d_loc, o_loc)  # half of the usual b
    c = np.einsum("pi,pi->p", o_loc, o_loc)[:, None] - 1.0
    disc = b * b - a * c
    ok = disc >= 0.0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    t = np.where(ok, (-b - sq) / a, np.inf)
    t = np.where(t > 0.0, t, np.inf)
    which = np.argmin(t, axis=0)
    cols = np.arange(n)
    t_best = t[which, cols]
    # Closest approach of the ray to the centre in unit-sphere coordinates: sqrt(c + 1 - b^2 / a).
    q2 = (c[:, 0][which] + 1.0) - b[which, cols] ** 2 / a[which, cols]
    edge = np.sqrt(np.clip(q2, 0.0, 1.0))
    hit = np.isfinite(t_best)
    return t_best, np.where(hit, which, -1), np.where(hit, edge, 0.0)
