"""Collision shapes as convex point sets: mesh file readers and primitive tessellations.

MuJoCo collides a mesh geom as the convex hull of its vertices, so only the vertices of a
collision mesh matter. Primitives (box, sphere, cylinder, capsule) are turned into vertex
sets too; for curved ones the hull lies inside the true surface and ``surface_error`` [m]
bounds how far any point of the true surface is from the hull (it is added to the coverage
radius).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial import ConvexHull

from psf_gym.errors import RobotModelError

#: Largest chord error [m] accepted when tessellating curved primitives.
PRIMITIVE_TOLERANCE = 2e-4


class ConvexPiece(NamedTuple):
    """One collision geometry, as the convex hull of ``vertices``.

    Attributes:
        name: Geometry name (from the robot description; generated when unnamed).
        body: Name of the body (MJCF) or link (URDF) that carries it.
        vertices: (V, 3) points in the body frame [m]; the shape is their convex hull.
        surface_error: Bound [m] on the distance from the true surface to the hull (0 for
            meshes and boxes).
    """

    name: str
    body: str
    vertices: np.ndarray
    surface_error: float


def read_mesh_vertices(path: str | Path, scale=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Read the vertices of an STL (binary or ASCII) or OBJ file.

    Vertices are rounded to float32 first, as MuJoCo stores them, so that the hull is
    the one the simulator collides with.

    Args:
        path: Mesh file.
        scale: Per-axis scale applied to the vertices.

    Returns:
        (V, 3) float64 vertices [m].

    Raises:
        RobotModelError: If the file is missing, of an unsupported format, or empty.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotModelError(f"mesh file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".stl":
        verts = _read_stl(path)
    elif suffix == ".obj":
        verts = _read_obj(path)
    else:
        raise RobotModelError(f"unsupported mesh format {suffix!r} ({path}); valid: .stl, .obj")
    if verts.shape[0] < 4:
        raise RobotModelError(f"mesh {path} has {verts.shape[0]} vertices; a hull needs >= 4")
    verts = np.unique(verts.astype(np.float32), axis=0).astype(np.float64)
    return verts * np.asarray(scale, dtype=np.float64)


def _read_stl(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if len(data) >= 84:
        n = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
        if len(data) == 84 + 50 * n:
            rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
            tris = np.frombuffer(data, dtype=rec, count=n, offset=84)
            return tris["v"].reshape(-1, 3).astype(np.float64)
    text = data.decode("ascii", errors="replace").split("\n")
    rows = [line.split()[1:4] for line in text if line.strip().startswith("vertex")]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def _read_obj(path: Path) -> np.ndarray:
    rows = [
        line.split()[1:4]
        for line in path.read_text(errors="replace").splitlines()
        if line.startswith("v ")
    ]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def box_vertices(half_extents) -> tuple[np.ndarray, float]:
    """The 8 corners of an axis-aligned box centred at the origin; exact (error 0)."""
    h = np.asarray(half_extents, dtype=np.float64)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
    return signs * h, 0.0


def _ring(radius: float, z: float, count: int) -> np.ndarray:
    ang = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.full(count, z)])


def _sphere_points(radius: float, count: int) -> np.ndarray:
    # Fibonacci sphere: near-uniform, so the largest hull face is small for its count.
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return radius * np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _inner_margin(vertices: np.ndarray, core: np.ndarray) -> float:
    """Smallest distance from the core points (inside the hull) to a hull facet plane."""
    eq = ConvexHull(vertices).equations  # n·x + d <= 0 inside, n unit
    return float(np.min(-(core @ eq[:, :3].T + eq[:, 3])))


def rounded_vertices(radius: float, half_length: float) -> tuple[np.ndarray, float]:
    """Vertices of a capsule along z (a sphere when ``half_length`` is 0) and its error.

    The hull contains the core segment dilated by its smallest facet distance ρ, so every
    point of the true surface is within ``radius - ρ`` of the hull.
    """
    count = 64
    while True:
        pts = _sphere_points(radius, count)
        shift = np.array([0.0, 0.0, half_length])
        pts = np.concatenate([pts + shift, pts - shift])
        core = np.array([[0.0, 0.0, half_length], [0.0, 0.0, -half_length]])
        err = radius - _inner_margin(pts, core)
        if err <= PRIMITIVE_TOLERANCE or count >= 65536:
            return pts, max(err, 0.0)
        count *= 2


def cylinder_vertices(radius: float, half_length: float) -> tuple[np.ndarray, float]:
    """Vertices of a cylinder along z: two regular k-gons with chord error r(1-cos(π/k))."""
    k = max(8, int(np.ceil(np.pi / np.arccos(1.0 - min(PRIMITIVE_TOLERANCE / radius, 1.0)))))
    pts = np.concatenate([_ring(radius, half_length, k), _ring(radius, -half_length, k)])
    return pts, float(radius * (1.0 - np.cos(np.pi / k)))


def transform(vertices: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Apply ``x -> R x + t`` to (V, 3) points."""
    return vertices @ np.asarray(rotation).T + np.asarray(translation)
