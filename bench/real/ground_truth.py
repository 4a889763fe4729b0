"""Build the BenchBot ground truth of a real TUM RGB-D recording from hand-drawn image boxes.

    python bench/real/ground_truth.py --sequence DATA/rgbd_dataset_freiburg1_rpy \
        [--annotations bench/real/fr1_rpy_annotations.json] [--out bench/real/fr1_rpy_ground_truth.json] \
        [--picture docs/images/fr1_rpy_ground_truth.png]

The method (docs/benchmarks.md, "A real recording"): the sequence's depth is fused with its
motion-capture poses into a TSDF (Open3D's VoxelBlockGrid, 1 cm voxels, every 2nd frame); the
floor and each table's top are the most populated horizontal planes of the fused cloud, the
tables' inside their footprints (least squares). Each object of our
classes was boxed by hand in one to three colour images (the annotation file). For each box its
pixels with depth are lifted into the map frame with that frame's pose, the points on or under
the plane the object stands on (within 8 mm) are left out, and the largest 3 cm-connected
cluster is the object's surface in that view; an object's points are its views' clusters
together, its box their 1st to 99th percentile on each axis, grown down to the plane it stands
on. A table is the points of the fused desk plane inside a hand-drawn footprint (1st to 99th
percentile), from the floor to its top; so are objects lying side by side that no cluster tells
apart (books): the fused points above the desk inside a footprint drawn on the top-down view.
The file's ``regions`` (map-frame boxes x0, y0, z0, x1, y1, z1) are where the ground truth is
complete: the annotation's regions and each floor object's box grown by 0.3 m. A map is scored
inside them (bench/bench_real.py). The picture shows every box projected into four frames
and top down over the fused cloud, so anyone can check it by eye.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from fusemap.ops.geometry import backproject, cuboid_corners, invert_pose, project, transform_points  # noqa: E402
from fusemap.sequence import open_sequence  # noqa: E402
from fusemap.types.classes import CLASS_LIST  # noqa: E402

VOXEL = 0.01
ON_PLANE = 0.008         # points this close to the supporting plane belong to it
CLUSTER_EPS = 0.03
PERCENTILES = (1.0, 99.0)
REGION_MARGIN = 0.3      # metres: a floor object's box grown by this is a region where the ground truth is complete


def fuse(seq, step: int = 2, max_depth: float = 3.0):
    """The sequence's depth fused with its poses: a legacy open3d point cloud (TSDF surface)."""
    import open3d as o3d
    import open3d.core as o3c

    K = o3c.Tensor(seq.K, o3c.float64)
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=VOXEL, block_resolution=16, block_count=60000,
        device=o3c.Device("CPU:0"))
    for i in range(0, len(seq), step):
        f = seq.frame(i)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(f.depth * 1000).astype(np.uint16)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.rgb)))
        extrinsic = o3c.Tensor(np.linalg.inv(f.T_map_cam), o3c.float64)
        blocks = grid.compute_unique_block_coordinates(depth, K, extrinsic, 1000.0, max_depth)
        grid.integrate(blocks, depth, color, K, extrinsic, 1000.0, max_depth)
    return grid.extract_point_cloud().to_legacy()


def plane_through(cloud, z_range, footprint=None) -> np.ndarray:
    """(a, b, c, d), c > 0, of the most populated horizontal plane among the points with z in
    ``z_range`` (and x, y inside ``footprint``): the densest 1 cm height bin, then a least-squares
    plane through the points near it, refitted twice to the points within 1 cm (deterministic,
    unlike RANSAC)."""
    P = np.asarray(cloud.points)
    P = P[(P[:, 2] > z_range[0]) & (P[:, 2] < z_range[1])]
    if footprint is not None:
        P = P[inside(P, footprint)]
    counts, edges = np.histogram(P[:, 2], bins=np.arange(z_range[0], z_range[1] + 0.01, 0.01))
    z0 = edges[counts.argmax()] + 0.005
    near = P[np.abs(P[:, 2] - z0) < 0.02]
    for _ in range(3):
        centre = near.mean(axis=0)
        normal = np.linalg.svd(near - centre, full_matrices=False)[2][-1]
        normal = normal if normal[2] > 0 else -normal
        plane = np.append(normal, -normal @ centre)
        near = P[np.abs(P @ normal + plane[3]) < 0.01]
    return plane


def inside(points: np.ndarray, footprint) -> np.ndarray:
    x0, y0, x1, y1 = footprint
    return (points[:, 0] > x0) & (points[:, 0] < x1) & (points[:, 1] > y0) & (points[:, 1] < y1)


def height(points: np.ndarray, plane: np.ndarray) -> np.ndarray:
    return points @ plane[:3] + plane[3]


def plane_z(plane: np.ndarray, x: float, y: float) -> float:
    a, b, c, d = plane
    return float(-(a * x + b * y + d) / c)


def largest_cluster(points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    if len(points) == 0:
        return points
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(pc.cluster_dbscan(eps=CLUSTER_EPS, min_points=10))
    if labels.max() < 0:
        return points[:0]
    return points[labels == np.bincount(labels[labels >= 0]).argmax()]


def view_points(seq, frame: int, box, plane: np.ndarray, max_depth: float = np.inf, stride: int = 2) -> np.ndarray:
    """The object's surface seen in one hand-drawn box: its pixels' points off the plane (and
    nearer than ``max_depth``, where the box shows a far wall through the object), the largest
    cluster."""
    f = seq.frame(frame)
    x0, y0, x1, y1 = box
    mask = np.zeros(f.depth.shape, bool)
    mask[y0:y1:stride, x0:x1:stride] = True
    mask &= (f.depth > 0) & (f.depth < max_depth)
    world = transform_points(f.T_map_cam, backproject(f.depth, f.K, mask))
    return largest_cluster(world[height(world, plane) > ON_PLANE])


def object_box(seq, annotation: dict, planes: dict) -> dict:
    plane = planes[annotation["on"]]
    points = np.concatenate([view_points(seq, *view, plane=plane) if len(view) == 2 else
                             view_points(seq, view[0], view[1], plane, max_depth=view[2]) for view in annotation["views"]])
    if len(points) < 20:
        raise SystemExit(f"{annotation['name']}: only {len(points)} points in its boxes")
    lo, hi = np.percentile(points, PERCENTILES, axis=0)
    lo[2] = min(lo[2], plane_z(plane, *(lo[:2] + hi[:2]) / 2))
    return _object(annotation, lo, hi, len(points))


def footprint_box(cloud, annotation: dict, planes: dict) -> dict:
    """A table: the fused desk plane's points inside the footprint, from the floor to its top.
    Anything else (books lying side by side, which no cluster tells apart): the fused points
    above the desk plane inside the footprint, from the desk up."""
    P = np.asarray(cloud.points)
    plane = planes[annotation["name"] if annotation["class"] == "table" else annotation["on"]]
    within, h = inside(P, annotation["footprint"]), height(P, plane)
    if annotation["class"] == "table":
        points = P[within & (np.abs(h) < ON_PLANE)]
    else:
        points = P[within & (h > ON_PLANE) & (h < 0.5)]
    lo, hi = np.percentile(points, PERCENTILES, axis=0)
    centre = (lo[:2] + hi[:2]) / 2
    if annotation["class"] == "table":
        lo[2], hi[2] = plane_z(planes["floor"], *centre), plane_z(plane, *centre)
    else:
        lo[2] = plane_z(plane, *centre)
    return _object(annotation, lo, hi, len(points))


def _object(annotation: dict, lo: np.ndarray, hi: np.ndarray, n: int) -> dict:
    return {"class": annotation["class"], "name": annotation["name"],
            "centroid": [round(float(v), 4) for v in (lo + hi) / 2],
            "extent": [round(float(v), 4) for v in hi - lo], "points": int(n)}


EDGES = [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6), (5, 7), (6, 7)]


def picture(seq, cloud, objects: list[dict], frames, out: Path) -> None:
    """Every box projected into ``frames`` and top down over the fused cloud."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fusemap.viz.palette import class_hex

    fig, axes = plt.subplots(2, 3, figsize=(18, 9.5))
    for ax, i in zip(axes.flat, frames):
        f = seq.frame(i)
        ax.imshow(f.rgb)
        world_to_cam = invert_pose(f.T_map_cam)
        for o in objects:
            uv, z = project(transform_points(world_to_cam, cuboid_corners(o["centroid"], o["extent"])), f.K)
            if (z < 0.1).any():
                continue
            colour = class_hex(o["class"])
            for a, b in EDGES:
                ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, lw=1.2)
        ax.set_xlim(0, f.rgb.shape[1]); ax.set_ylim(f.rgb.shape[0], 0); ax.set_axis_off()
        ax.set_title(f"frame {i}", fontsize=9)
    top = axes.flat[len(frames)]
    for ax in axes.flat[len(frames) + 1:]:
        ax.set_axis_off()
    P, C = np.asarray(cloud.points), np.asarray(cloud.colors)
    C = C / 255 if C.max() > 1.5 else C
    keep = (P[:, 2] > 0.1) & (P[:, 2] < 2.0)
    order = np.argsort(P[keep, 2])
    top.scatter(P[keep, 0][order], P[keep, 1][order], c=np.clip(C[keep][order], 0, 1), s=0.3)
    for o in objects:
        (x, y, _), (dx, dy, _) = o["centroid"], o["extent"]
        top.add_patch(plt.Rectangle((x - dx / 2, y - dy / 2), dx, dy, fill=False, color=class_hex(o["class"]), lw=1.3))
        top.text(x, y, o["class"], fontsize=7, ha="center", va="center")
    top.set_aspect("equal"); top.set_title("top down (map frame, metres)", fontsize=9)
    fig.suptitle(f"{seq.name}: the hand-built ground truth, {len(objects)} objects", fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=60)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", required=True, help="the TUM RGB-D folder")
    ap.add_argument("--annotations", default=str(HERE / "fr1_rpy_annotations.json"))
    ap.add_argument("--out", default=str(HERE / "fr1_rpy_ground_truth.json"))
    ap.add_argument("--picture", default=None, help="PNG of the boxes over frames and the fused cloud")
    args = ap.parse_args(argv)
    seq = open_sequence(args.sequence)
    notes = json.loads(Path(args.annotations).read_text())
    print(f"fusing {len(seq)} frames ...", file=sys.stderr, flush=True)
    cloud = fuse(seq)
    planes = {"floor": plane_through(cloud, (-0.2, 0.3))}
    planes |= {a["name"]: plane_through(cloud, (0.6, 0.9), a["footprint"]) for a in notes["footprints"] if a["class"] == "table"}
    objects = [object_box(seq, a, planes) for a in notes["objects"]] + [footprint_box(cloud, a, planes) for a in notes["footprints"]]
    regions = [r["box"] for r in notes["regions"]]
    regions += [[round(float(v), 4) for v in (np.subtract(o["centroid"], np.divide(o["extent"], 2)) - REGION_MARGIN).tolist()
                 + (np.add(o["centroid"], np.divide(o["extent"], 2)) + REGION_MARGIN).tolist()]
                for o, a in zip(objects, notes["objects"]) if a["on"] == "floor"]
    doc = {"ground_truth": {"objects": [{k: o[k] for k in ("class", "centroid", "extent")} | {"id": i, "name": o["name"]}
                                        for i, o in enumerate(objects)],
                            "class_list": list(CLASS_LIST)},
           "regions": regions,
           "sequence": notes["sequence"], "method": "bench/real/ground_truth.py",
           "planes": {k: [round(float(v), 5) for v in p] for k, p in planes.items()}}
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    for o in objects:
        print(f"{o['class']:10s} {o['name']:28s} centre {np.round(o['centroid'], 2)} extent {np.round(o['extent'], 2)} ({o['points']} points)")
    if args.picture:
        frames = sorted({v[0] for a in notes["objects"] for v in a["views"]})[:5]
        picture(seq, cloud, objects, frames, Path(args.picture))
    return 0


if __name__ == "__main__":
    sys.exit(main())
