"""Read the collision geometry of an MJCF file, with MuJoCo's own semantics.

pinocchio's MJCF parser builds the kinematics correctly but drops default-class geom
positions (it places fr3.xml's finger pads at the finger origin), so the collision
geometry is read here: default classes with inheritance, ``childclass``, geom frames
(pos + quat/euler/axisangle/xyaxes/zaxis/fromto), mesh assets (scale, meshdir). A geom is a
collision geom when its ``contype`` or ``conaffinity`` is non-zero, as in MuJoCo.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from psf_gym.errors import RobotModelError
from psf_gym.robot import mesh as meshes
from psf_gym.robot.mesh import ConvexPiece


def _floats(text: str | None, n: int | None = None) -> np.ndarray | None:
    if text is None:
        return None
    vals = np.array([float(v) for v in text.split()], dtype=np.float64)
    if n is not None and vals.size != n:
        raise RobotModelError(f"MJCF attribute {text!r} must have {n} numbers")
    return vals


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    h = 0.5 * angle
    return _quat_to_matrix(np.concatenate([[np.cos(h)], np.sin(h) * axis]))


def _z_to(direction: np.ndarray) -> np.ndarray:
    """Minimal rotation taking +z onto ``direction`` (MuJoCo's zaxis/fromto frame)."""
    d = direction / np.linalg.norm(direction)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3) if d[2] > 0 else np.diag([1.0, -1.0, -1.0])
    return _axis_angle(axis / s, float(np.arctan2(s, d[2])))


class _Compiler:
    def __init__(self, root: ET.Element, base: Path) -> None:
        comp = root.find("compiler")
        attrib = {} if comp is None else comp.attrib
        self.degree = attrib.get("angle", "degree") == "degree"
        self.eulerseq = attrib.get("eulerseq", "xyz")
        assetdir = attrib.get("assetdir")
        meshdir = attrib.get("meshdir", assetdir)
        self.meshdir = base if meshdir is None else (base / meshdir)

    def angle(self, value: float) -> float:
        return np.deg2rad(value) if self.degree else value

    def rotation(self, a: dict[str, str]) -> np.ndarray:
        if "quat" in a:
            return _quat_to_matrix(_floats(a["quat"], 4))
        if "axisangle" in a:
            v = _floats(a["axisangle"], 4)
            return _axis_angle(v[:3], self.angle(v[3]))
        if "zaxis" in a:
            return _z_to(_floats(a["zaxis"], 3))
        if "xyaxes" in a:
            v = _floats(a["xyaxes"], 6)
            x = v[:3] / np.linalg.norm(v[:3])
            y = v[3:] - x * (x @ v[3:])
            y /= np.linalg.norm(y)
            return np.column_stack([x, y, np.cross(x, y)])
        if "euler" in a:
            rot = np.eye(3)
            for axis_name, ang in zip(self.eulerseq, _floats(a["euler"], 3), strict=True):
                r = _axis_angle(np.eye(3)["xyz".index(axis_name.lower())], self.angle(ang))
                rot = rot @ r if axis_name.islower() else r @ rot
            return rot
        return np.eye(3)


def _defaults(root: ET.Element) -> dict[str, dict[str, dict[str, str]]]:
    """Class name -> element tag -> attributes, with parent classes merged in."""
    out: dict[str, dict[str, dict[str, str]]] = {}

    def visit(node: ET.Element, inherited: dict[str, dict[str, str]]) -> None:
        name = node.get("class", "main")
        mine = {tag: dict(attrs) for tag, attrs in inherited.items()}
        for child in node:
            if child.tag != "default":
                mine[child.tag] = {**mine.get(child.tag, {}), **child.attrib}
        out[name] = mine
        for child in node:
            if child.tag == "default":
                visit(child, mine)

    for top in root.findall("default"):
        visit(top, {})
    out.setdefault("main", {})
    return out


def read_collision_geometry(path: str | Path) -> list[ConvexPiece]:
    """Collision geoms of an MJCF file, each as a convex vertex set in its body frame.

    Args:
        path: The MJCF (MuJoCo XML) file.

    Returns:
        One :class:`ConvexPiece` per collision geom, in document order. Unnamed geoms
        are named ``"{body}_collision_{k}"`` (k-th collision geom of the body).

    Raises:
        RobotModelError: On an unreadable file, ``<include>``, or an unsupported geom type
            (plane, hfield, ellipsoid, sdf).
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RobotModelError(f"cannot read MJCF file {path}: {exc}") from exc
    if root.find(".//include") is not None:
        raise RobotModelError(f"{path}: <include> is not supported; pass a flattened MJCF")
    comp = _Compiler(root, path.parent)
    defaults = _defaults(root)
    mesh_files: dict[str, tuple[Path, np.ndarray]] = {}
    for m in root.iter("mesh"):
        if m.get("file") is None:
            continue
        attrs = {**defaults.get(m.get("class", "main"), {}).get("mesh", {}), **m.attrib}
        name = attrs.get("name", Path(attrs["file"]).stem)
        scale = _floats(attrs.get("scale", "1 1 1"), 3)
        mesh_files[name] = (comp.meshdir / attrs["file"], scale)

    pieces: list[ConvexPiece] = []
    cache: dict[str, np.ndarray] = {}

    def visit(body: ET.Element, childclass: str) -> None:
        bname = body.get("name", "world")
        count = 0
        for el in body:
            if el.tag != "geom":
                continue
            a = {**defaults.get(el.get("class", childclass), {}).get("geom", {}), **el.attrib}
            if int(a.get("contype", "1")) == 0 and int(a.get("conaffinity", "1")) == 0:
                continue
            verts, err = _geom_vertices(a, comp, mesh_files, cache, path)
            name = a.get("name") or f"{bname}_collision_{count}"
            pieces.append(ConvexPiece(name, bname, verts, err))
            count += 1
        for el in body:
            if el.tag == "body":
                visit(el, el.get("childclass", childclass))

    for wb in root.findall("worldbody"):
        visit(wb, "main")
    return pieces


def _geom_vertices(a, comp: _Compiler, mesh_files, cache, path) -> tuple[np.ndarray, float]:
    gtype = a.get("type", "mesh" if "mesh" in a else "sphere")
    size = _floats(a.get("size", "0 0 0"))
    rot, pos = comp.rotation(a), _floats(a.get("pos", "0 0 0"), 3)
    half = float(size[1]) if size.size > 1 else 0.0
    if "fromto" in a and gtype in ("capsule", "cylinder", "box"):
        ft = _floats(a["fromto"], 6)
        pos, rot = 0.5 * (ft[:3] + ft[3:]), _z_to(ft[3:] - ft[:3])
        half = 0.5 * float(np.linalg.norm(ft[3:] - ft[:3]))
    if gtype == "mesh":
        mname = a.get("mesh")
        if mname not in mesh_files:
            raise RobotModelError(f"{path}: geom uses unknown mesh {mname!r}")
        if mname not in cache:
            cache[mname] = meshes.read_mesh_vertices(*mesh_files[mname])
        verts, err = cache[mname], 0.0
    elif gtype == "box":
        if size.size < (2 if "fromto" in a else 3):
            raise RobotModelError(f"{path}: box geom {a.get('name', '')!r} needs 3 sizes")
        # with fromto, size gives the x/y half sizes and the segment the z half length
        hz = half if "fromto" in a else float(size[2])
        verts, err = meshes.box_vertices([size[0], size[1], hz])
    elif gtype == "sphere":
        verts, err = meshes.rounded_vertices(float(size[0]), 0.0)
    elif gtype == "capsule":
        verts, err = meshes.rounded_vertices(float(size[0]), half)
    elif gtype == "cylinder":
        verts, err = meshes.cylinder_vertices(float(size[0]), half)
    else:
        raise RobotModelError(
            f"{path}: collision geom type {gtype!r} is not supported; "
            "valid: mesh, box, sphere, capsule, cylinder"
        )
    return meshes.transform(verts, rot, pos), err
