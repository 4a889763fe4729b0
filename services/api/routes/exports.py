"""A job's map as files a 3D tool opens: ``/jobs/{id}/map.ply`` and ``/jobs/{id}/map.glb``.

One coloured box per object of ``/jobs/{id}/map/objects`` (the same filters apply), written by
:mod:`fusemap.viz.exports` (trimesh): in the glTF a node per object named ``<id> <class> <p>``,
in the PLY one 8-vertex connected component per object with an ``object_id`` vertex property.
"""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from fusemap.viz.exports import glb_bytes, ply_bytes
from services.api.deps import JobsDep, MapsDep
from services.api.routes.maps import ObjectFilter
from services.api.schemas import error_responses, map_object_list

router = APIRouter(prefix="/jobs/{job_id}", tags=["maps"])
# PLY has no registered media type: a binary file of no standard type is application/octet-stream.
# model/gltf-binary is glTF 2.0's registered one (IANA).
MEDIA = {"ply": "application/octet-stream", "glb": "model/gltf-binary"}
BINARY = {"type": "string", "format": "binary"}
PLY_EXAMPLE = ("ply\nformat binary_little_endian 1.0\n"
               "comment FuseMap object map: one box per object, map frame (z up, metres)\n"
               "comment object 3 chair 0.81\nelement vertex 8\nproperty float x\nproperty float y\nproperty float z\n"
               "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
               "property int object_id\nelement face 12\nproperty list uchar int vertex_indices\nend_header\n"
               "(then the vertices and faces, binary)")
EXAMPLES = {"ply": {"example": PLY_EXAMPLE},
            "glb": {"examples": {"glTF 2.0 binary": {
                "summary": "the 12-byte header (magic 'glTF', version 2, length), a JSON chunk naming one node per "
                           "object ('3 chair 0.81'), then a BIN chunk with the boxes' vertices"}}}}
DESCRIPTIONS = {"ply": "the map as binary PLY: one 8-vertex box per object with an object_id vertex property, "
                       "coloured by class",
                "glb": "the map as glTF 2.0 binary: one node per object named '<id> <class> <p>'"}


def _objects(jobs, maps, job_id: str, chosen) -> list[dict]:
    job = jobs.get(job_id)
    m = maps.map(job_id, owner=job.owners.get("mapper"))
    return map_object_list(m, chosen(m.objects)).model_dump(by_alias=True)["objects"]


def _file(job_id: str, kind: str, data: bytes) -> Response:
    return Response(data, media_type=MEDIA[kind],
                    headers={"Content-Disposition": f'attachment; filename="{job_id}-map.{kind}"'})


def _responses(kind: str) -> dict:
    """The OpenAPI answers of an export: the file (its media type, an example, the download's
    name) or an ErrorBody."""
    disposition = {"Content-Disposition": {"description": f'attachment; filename="<job>-map.{kind}"',
                                           "schema": {"type": "string"}}}
    return {200: {"description": DESCRIPTIONS[kind], "headers": disposition,
                  "content": {MEDIA[kind]: {"schema": BINARY, **EXAMPLES[kind]}}},
            **error_responses(400, 404, 503)}


@router.get("/map.ply", response_class=Response, operation_id="get_map_ply", summary="The map as PLY",
            responses=_responses("ply"))
def get_map_ply(job_id: str, jobs: JobsDep, maps: MapsDep, chosen: ObjectFilter) -> Response:
    """Binary PLY in the map frame (z up, metres): one box per object, coloured by class."""
    return _file(job_id, "ply", ply_bytes(_objects(jobs, maps, job_id, chosen)))


@router.get("/map.glb", response_class=Response, operation_id="get_map_glb", summary="The map as glTF binary",
            responses=_responses("glb"))
def get_map_glb(job_id: str, jobs: JobsDep, maps: MapsDep, chosen: ObjectFilter) -> Response:
    """glTF binary (y up, as glTF has it): one node per object named ``<id> <class> <p>``."""
    return _file(job_id, "glb", glb_bytes(_objects(jobs, maps, job_id, chosen)))
