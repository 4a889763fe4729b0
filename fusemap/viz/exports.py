"""A map as files a 3D tool opens: glTF binary (``.glb``) and PLY, one coloured box per object,
written with trimesh.

The objects are the rows of ``GET /jobs/{id}/map/objects`` (``id``, ``class``, ``probability``,
``centroid``, ``extent``), so the API's ``/jobs/{id}/map.glb`` and ``fusemap job --out`` write
the same bytes from the same map.

- **glTF**: one node per object named ``"<id> <class> <p>"`` (``"17 chair 0.81"``) holding an
  8-vertex, 12-triangle box in the class colour (translucent, so a table does not hide the chairs
  under it), with the object's fields in the node's ``extras``. glTF is y-up; the boxes hang
  under one root node, ``map``, that turns FuseMap's z-up map frame into it, so a viewer shows the
  floor as the floor and the node-local coordinates stay map metres. Where object points are
  given (``points={id: (N, 3) array}``), they are a point-cloud node ``"<id> <class> points"``.
- **PLY**: one mesh in map coordinates (z up, metres) in which every box is its own connected
  component of 8 vertices and 12 triangles, coloured by class; the vertex property
  ``object_id`` says which object each vertex belongs to, and the header's comments list the
  objects (``comment object <id> <class> <p>``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import trimesh
from trimesh.exchange.gltf import export_glb
from trimesh.exchange.ply import export_ply
from trimesh.visual.material import PBRMaterial

from fusemap.viz.palette import class_rgb

GLB_ALPHA = 0.45                 # box opacity in the glTF
MIN_EXTENT = 1e-3                # metres: a flat box still has a volume
# glTF's y-up frame from FuseMap's z-up map frame: (x, y, z) -> (x, z, -y)
Z_UP_TO_Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float64)
ROOT = "map"
# The unit cube's corners and triangles (outward faces), as trimesh.creation.box builds it.
_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], np.float64)
_FACES = np.array([[1, 3, 0], [4, 1, 0], [0, 3, 2], [2, 4, 0], [1, 7, 3], [5, 1, 4],
                   [5, 7, 1], [3, 7, 2], [6, 4, 2], [2, 7, 6], [6, 5, 4], [7, 5, 6]], np.int64)


def node_name(obj: Mapping) -> str:
    """The glTF node name of an object: ``"<id> <class> <p>"``."""
    return f"{int(obj['id'])} {obj['class']} {float(obj['probability']):.2f}"


def box_vertices(centroid: Sequence[float], extent: Sequence[float]) -> np.ndarray:
    """The 8 corners (8, 3) of an axis-aligned box."""
    e = np.maximum(np.asarray(extent, np.float64), MIN_EXTENT)
    return np.asarray(centroid, np.float64) + _CORNERS * e


def _box_mesh(obj: Mapping, alpha: float):
    rgba = np.append(class_rgb(obj["class"]), int(round(alpha * 255))).astype(np.uint8)
    mesh = trimesh.Trimesh(box_vertices(obj["centroid"], obj["extent"]), _FACES.copy(), process=False,
                           vertex_colors=np.tile(rgba, (8, 1)))
    return mesh


def map_scene(objects: Iterable[Mapping], points: Mapping[int, np.ndarray] | None = None):
    """A :class:`trimesh.Scene` of the map: a root node ``map`` (z-up to y-up) and one box node
    per object (and a point-cloud node per object with points)."""
    scene = trimesh.Scene(base_frame="world")
    scene.graph.update(frame_from="world", frame_to=ROOT, matrix=Z_UP_TO_Y_UP)
    for obj in objects:
        name = node_name(obj)
        mesh = _box_mesh(obj, GLB_ALPHA)
        rgba = mesh.visual.vertex_colors[0]
        mesh.visual = trimesh.visual.TextureVisuals(material=PBRMaterial(
            name=str(obj["class"]), baseColorFactor=rgba, alphaMode="BLEND", doubleSided=True,
            metallicFactor=0.0, roughnessFactor=0.9))
        mesh.metadata = {k: obj[k] for k in ("id", "class", "probability", "centroid", "extent") if k in obj}
        scene.add_geometry(mesh, geom_name=name, node_name=name, parent_node_name=ROOT)
        pts = None if points is None else points.get(int(obj["id"]))
        if pts is not None and len(pts):
            cloud = trimesh.PointCloud(np.asarray(pts, np.float64).reshape(-1, 3),
                                       colors=np.tile(np.append(class_rgb(obj["class"]), 255), (len(pts), 1)))
            pname = f"{int(obj['id'])} {obj['class']} points"
            scene.add_geometry(cloud, geom_name=pname, node_name=pname, parent_node_name=ROOT)
    return scene


def glb_bytes(objects: Iterable[Mapping], points: Mapping[int, np.ndarray] | None = None) -> bytes:
    """The map as glTF binary (see the module's description)."""
    return export_glb(map_scene(objects, points))


def ply_bytes(objects: Iterable[Mapping]) -> bytes:
    """The map as binary PLY (see the module's description)."""
    objects = list(objects)
    n = len(objects)
    vertices = np.zeros((8 * n, 3), np.float64)
    colors = np.zeros((8 * n, 4), np.uint8)
    for i, obj in enumerate(objects):
        vertices[8 * i:8 * i + 8] = box_vertices(obj["centroid"], obj["extent"])
        colors[8 * i:8 * i + 8] = np.append(class_rgb(obj["class"]), 255)
    faces = (_FACES[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)
    mesh = trimesh.Trimesh(vertices, faces, process=False, vertex_colors=colors if n else None)
    mesh.vertex_attributes["object_id"] = np.repeat([int(o["id"]) for o in objects], 8).astype(np.int32)
    data = export_ply(mesh, encoding="binary")
    comments = b"".join(f"comment object {node_name(o)}\n".encode() for o in objects)
    head, sep, body = data.partition(b"end_header\n")
    first, nl, rest = head.partition(b"\n")          # "ply", then the format line
    fmt, nl2, rest = rest.partition(b"\n")
    return first + nl + fmt + nl2 + b"comment FuseMap object map: one box per object, map frame (z up, metres)\n" \
        + comments + rest + sep + body


def write_exports(out: str | Path, objects: Iterable[Mapping], points: Mapping[int, np.ndarray] | None = None,
                  stem: str = "map") -> list[Path]:
    """``<stem>.ply`` and ``<stem>.glb`` under ``out``; their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    objects = list(objects)
    ply, glb = out / f"{stem}.ply", out / f"{stem}.glb"
    ply.write_bytes(ply_bytes(objects))
    glb.write_bytes(glb_bytes(objects, points))
    return [ply, glb]
