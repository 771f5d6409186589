"""Ray casting primitives against closed-form answers, and line-crossing properties."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.simulator.generate import crossing_direction
from shared.sim.raycast import ray_box_entry, ray_box_exit, ray_ellipsoids, ray_vertical_cylinder
from shared.sim.scenes import CountingLine


def _unit(v: list[list[float]]) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return np.asarray(a / np.linalg.norm(a, axis=1, keepdims=True))


def test_box_entry_and_exit() -> None:
    o = np.zeros(3)
    d = _unit([[1, 0, 0], [-1, 0, 0], [1, 1, 0], [0, 0, 1]])
    t = ray_box_entry(o, d, np.array([2.0, -1.0, -1.0]), np.array([3.0, 1.0, 1.0]))
    assert np.isclose(t[0], 2.0) and np.isinf(t[1]) and np.isinf(t[2]) and np.isinf(t[3])
    # From inside, entry is "no hit" and exit is the distance to the inner wall.
    lo, hi = np.array([-1.0, -2.0, -3.0]), np.array([4.0, 5.0, 6.0])
    assert np.all(np.isinf(ray_box_entry(o, d, lo, hi)))
    assert np.allclose(ray_box_exit(o, d, lo, hi), [4.0, 1.0, 4.0 * np.sqrt(2.0), 6.0])


def test_vertical_cylinder() -> None:
    o = np.array([0.0, 0.0, 1.0])
    d = _unit([[1, 0, 0], [1, 0, 1], [-1, 0, 0]])
    t = ray_vertical_cylinder(o, d, np.array([5.0, 0.0]), 1.0, 0.0, 3.0)
    assert np.isclose(t[0], 4.0)
    assert np.isinf(t[1])  # reaches the cylinder at z = 5, above its top
    assert np.isinf(t[2])  # behind the origin
    down = _unit([[1, 0, -0.2]])
    t_down = ray_vertical_cylinder(o, down, np.array([5.0, 0.0]), 1.0, 0.0, 3.0)[0]
    assert np.isclose(t_down, 4.0 * np.sqrt(1.0 + 0.04))  # hits at z = 0.2


def test_ellipsoids_match_a_sphere_and_pick_the_nearest() -> None:
    o = np.zeros(3)
    d = _unit([[1, 0, 0], [1, 0.1, 0], [0, 1, 0], [1, 0.5, 0]])
    centres = np.array([[5.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    radii = np.array([1.0, 0.2])
    m = np.stack([np.eye(3) / r for r in radii])
    t, which, edge = ray_ellipsoids(o, d, centres, m)
    assert np.isclose(t[0], 2.8) and which[0] == 1 and edge[0] < 1e-9  # the small near sphere, dead centre
    # Ray 1 passes the small sphere at 3 * sin(angle) ~ 0.3 > 0.2 and hits the big one.
    ang = np.arctan2(0.1, 1.0)
    dist = 5.0 * np.sin(ang)
    assert which[1] == 0 and np.isclose(t[1], 5.0 * np.cos(ang) - np.sqrt(1.0 - dist**2))
    assert np.isclose(edge[1], dist)
    assert which[2] == -1 and np.isinf(t[2])
    assert which[3] == -1  # misses both (closest approach 2.24 m from the big centre)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5),
    st.floats(-0.99, 0.99), st.floats(0.05, 2.0), st.floats(-3, 3),
)  # fmt: skip
def test_crossing_direction_properties(
    ax: float, ay: float, bx: float, by: float, u: float, depth: float, along: float
) -> None:
    a, b = np.array([ax, ay]), np.array([bx, by])
    if np.linalg.norm(b - a) < 0.1:
        return
    line = CountingLine("l", (ax, ay), (bx, by))
    mid = a + (b - a) * (u + 1.0) / 2.0
    left = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    p_right, p_left = mid - left * depth, mid + left * depth
    assert crossing_direction(line, p_right, p_left) == "in"
    assert crossing_direction(line, p_left, p_right) == "out"
    # Beside the segment (beyond an end point), no crossing.
    shift = (b - a) * (1.5 + abs(along))
    assert crossing_direction(line, p_right + shift, p_left + shift) is None
    # A step that stays on one side never counts.
    assert crossing_direction(line, p_right, p_right - left * 0.3) is None
