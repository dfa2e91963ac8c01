"""Procedural furnished rooms, a ray-cast RGB-D renderer and hand-held camera paths: the ground truth
behind the synthetic sources.

In: a numpy ``Generator`` (everything is deterministic from it) and a few size knobs.
Out:
- `generate_room` -> `Room`: a triangle mesh in the aligned frame (z-up, metres, floor at z = 0, room
  centred on the origin) with per-vertex colour and per-vertex object index, plus the `RoomObject` list
  (floor, four walls, a door, furniture, some of it stacked or touching, and unannotated clutter last).
  There is no ceiling, so cameras see in from above the walls too.
- `RoomRenderer.render` -> `RenderedView`: rgb (barycentric vertex colours), z-depth in metres and an
  object-index image for an `Intrinsics` and an OpenCV camera_to_world, via Open3D ray casting.
- `scan_trajectory` -> (F, 4, 4) OpenCV camera_to_world poses of a smooth loop through the free space.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import open3d as o3d
from scipy.interpolate import CubicSpline

from g3dlf_data.scan.geometry import pixel_rays, yaw_rotation
from g3dlf_data.scan.scene import UNANNOTATED, Intrinsics

NO_OBJECT = -1  # object-index image value where a ray hits nothing

# Which faces of its box an object shows: furniture has no bottom, walls and floor are one-sided.
FURNITURE_FACES = ("top", "+x", "-x", "+y", "-y")
WALL_FACES = ("+y",)
FLOOR_FACES = ("top",)


@dataclass(frozen=True)
class FurnitureSpec:
    """How a category is sized, coloured and placed.

    ``placement``: "wall" (back against a wall, facing in), "free" (anywhere, any yaw), "beside" (next to
    one of ``supports``, touching or nearly) or "on" (standing on top of one of ``supports``).
    """

    label: str
    size_min: tuple[float, float, float]
    size_max: tuple[float, float, float]
    placement: str
    color: tuple[int, int, int]
    supports: tuple[str, ...] = ()


CATALOGUE: dict[str, FurnitureSpec] = {
    spec.label: spec
    for spec in (
        FurnitureSpec("bed", (1.4, 1.9, 0.45), (1.8, 2.1, 0.6), "wall", (150, 110, 170)),
        FurnitureSpec("nightstand", (0.4, 0.38, 0.5), (0.5, 0.45, 0.6), "wall", (140, 95, 60)),
        FurnitureSpec("cabinet", (0.8, 0.45, 0.8), (1.2, 0.6, 2.0), "wall", (205, 190, 160)),
        FurnitureSpec("desk", (1.2, 0.6, 0.72), (1.6, 0.8, 0.76), "wall", (120, 85, 55)),
        FurnitureSpec("couch", (1.8, 0.85, 0.8), (2.2, 0.95, 0.9), "wall", (70, 90, 140)),
        FurnitureSpec("bookshelf", (0.8, 0.3, 1.6), (1.0, 0.35, 2.0), "wall", (160, 120, 80)),
        FurnitureSpec("toilet", (0.38, 0.6, 0.72), (0.42, 0.7, 0.8), "wall", (235, 235, 230)),
        FurnitureSpec("sink", (0.55, 0.42, 0.82), (0.7, 0.5, 0.88), "wall", (220, 225, 230)),
        FurnitureSpec("door", (0.8, 0.04, 2.0), (0.95, 0.05, 2.1), "wall", (175, 140, 100)),
        FurnitureSpec("table", (0.9, 0.8, 0.72), (1.6, 1.0, 0.76), "free", (180, 130, 80)),
        FurnitureSpec("coffee table", (0.9, 0.5, 0.4), (1.2, 0.6, 0.45), "free", (100, 70, 45)),
        FurnitureSpec("trash can", (0.28, 0.28, 0.4), (0.34, 0.34, 0.5), "free", (90, 100, 90)),
        FurnitureSpec(
            "chair", (0.42, 0.45, 0.85), (0.48, 0.52, 0.95), "beside", (200, 60, 50), ("table", "desk", "coffee table")
        ),
        FurnitureSpec("office chair", (0.5, 0.5, 0.9), (0.6, 0.6, 1.1), "beside", (40, 40, 45), ("desk", "table")),
        FurnitureSpec(
            "lamp", (0.22, 0.22, 0.4), (0.32, 0.32, 0.6), "on", (240, 220, 120), ("nightstand", "desk", "table")
        ),
        FurnitureSpec("pillow", (0.45, 0.32, 0.12), (0.6, 0.4, 0.16), "on", (235, 235, 240), ("bed", "couch")),
        FurnitureSpec(
            "box",
            (0.28, 0.25, 0.18),
            (0.5, 0.4, 0.35),
            "on",
            (190, 150, 90),
            ("cabinet", "table", "desk", "nightstand"),
        ),
    )
}
CLUTTER = FurnitureSpec("clutter", (0.15, 0.15, 0.1), (0.45, 0.4, 0.4), "free", (120, 120, 110))

# Scene type (ScanNet's sceneType spelling) -> (width range, depth range) in metres and furniture to place, in order.
SCENE_TYPES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[str, ...]]] = {
    "Bedroom / Hotel": (
        (3.8, 5.0),
        (3.6, 4.6),
        (
            "door",
            "bed",
            "nightstand",
            "nightstand",
            "cabinet",
            "desk",
            "trash can",
            "office chair",
            "lamp",
            "lamp",
            "pillow",
            "pillow",
            "box",
        ),
    ),
    "Living room / Lounge": (
        (4.5, 6.0),
        (4.0, 5.2),
        ("door", "couch", "bookshelf", "cabinet", "coffee table", "table", "chair", "chair", "pillow", "lamp", "box"),
    ),
    "Office": (
        (4.2, 5.8),
        (3.8, 5.0),
        (
            "door",
            "desk",
            "desk",
            "bookshelf",
            "cabinet",
            "table",
            "trash can",
            "office chair",
            "office chair",
            "chair",
            "lamp",
            "box",
        ),
    ),
    "Bathroom": ((3.0, 3.6), (2.8, 3.3), ("door", "toilet", "sink", "cabinet", "trash can", "box")),
}
STRUCTURE_LABELS = ("floor", "wall")
LIGHT_DIRECTION = np.array([0.35, 0.55, 0.76])


@dataclass(frozen=True)
class RoomObject:
    """One box-shaped object in the aligned frame; ``rests_on`` is the index of the object it stands on."""

    label: str
    center: np.ndarray  # (3,) box centre, metres
    size: np.ndarray  # (3,) extents along the box's own x, y, z
    yaw: float  # radians about +z
    color: np.ndarray  # (3,) uint8 base colour
    annotated: bool = True
    faces: tuple[str, ...] = FURNITURE_FACES
    rests_on: int | None = None

    def to_local(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) points in the box's own frame (origin at its centre, axes along its size)."""
        offset = np.asarray(xyz, dtype=np.float64) - self.center
        local = offset.copy()
        local[:, :2] = offset[:, :2] @ yaw_rotation(self.yaw)  # row-vector form of R^T @ p
        return local

    def distance(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) distance from points to the box (0 inside or on it)."""
        outside = np.maximum(np.abs(self.to_local(xyz)) - self.size / 2, 0.0)
        return np.linalg.norm(outside, axis=1)

    def footprint(self) -> np.ndarray:
        """(4, 2) floor-plan corners of the box."""
        half = self.size[:2] / 2
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
        return corners @ yaw_rotation(self.yaw).T + self.center[:2]

    @property
    def top(self) -> float:
        return float(self.center[2] + self.size[2] / 2)


@dataclass
class Room:
    """A furnished room as one mesh; annotated objects come first in ``objects``, unannotated clutter last."""

    scene_type: str
    width: float  # extent along x
    depth: float  # extent along y
    height: float  # wall height
    objects: list[RoomObject]
    vertices: np.ndarray  # (N, 3) float64, aligned frame
    triangles: np.ndarray  # (F, 3) int32
    colors: np.ndarray  # (N, 3) uint8
    vertex_object: np.ndarray  # (N,) int32 index into objects

    def object_aabb(self, index: int) -> np.ndarray:
        """(2, 3) min/max corner of one object's vertices."""
        xyz = self.vertices[self.vertex_object == index]
        return np.stack([xyz.min(axis=0), xyz.max(axis=0)])

    def vertex_instance(self) -> np.ndarray:
        """(N,) object index of each vertex, or -1 where its object is unannotated."""
        annotated = np.array([obj.annotated for obj in self.objects])
        return np.where(annotated[self.vertex_object], self.vertex_object, UNANNOTATED).astype(np.int32)


def _grid_steps(edge: np.ndarray, spacing: float) -> int:
    return max(2, int(np.ceil(np.linalg.norm(edge) / spacing)))


def _grid(origin: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """A parallelogram subdivided into a triangle grid of about ``spacing`` metres; normal = u x v."""
    nu, nv = _grid_steps(edge_u, spacing), _grid_steps(edge_v, spacing)
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = origin + a.reshape(-1, 1) * edge_u + b.reshape(-1, 1) * edge_v
    index = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    v00, v10, v01, v11 = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, 1:].ravel()
    triangles = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return vertices, triangles


def _box_faces(obj: RoomObject) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(origin, edge_u, edge_v) of the shown faces in the box's local frame, u x v pointing outwards."""
    hx, hy, hz = obj.size / 2
    faces = {
        "top": ((-hx, -hy, hz), (2 * hx, 0, 0), (0, 2 * hy, 0)),
        "+x": ((hx, -hy, -hz), (0, 2 * hy, 0), (0, 0, 2 * hz)),
        "-x": ((-hx, hy, -hz), (0, -2 * hy, 0), (0, 0, 2 * hz)),
        "+y": ((hx, hy, -hz), (-2 * hx, 0, 0), (0, 0, 2 * hz)),
        "-y": ((-hx, -hy, -hz), (2 * hx, 0, 0), (0, 0, 2 * hz)),
    }
    return [tuple(np.array(v, dtype=np.float64) for v in faces[name]) for name in obj.faces]


def _object_spacing(obj: RoomObject, spacing: float) -> float:
    """Furniture is meshed 1/0.6 times finer than the floor and walls."""
    return spacing if obj.label in STRUCTURE_LABELS else spacing * 0.6


def _spacing_for(objects: list[RoomObject], vertices: int) -> float:
    """The ``spacing`` whose mesh of ``objects`` has the most vertices not above ``vertices`` (bisection)."""

    def count(spacing: float) -> int:
        return sum(
            (_grid_steps(u, _object_spacing(obj, spacing)) + 1) * (_grid_steps(v, _object_spacing(obj, spacing)) + 1)
            for obj in objects
            for _, u, v in _box_faces(obj)
        )

    fine, coarse = 1e-3, 1.0
    for _ in range(40):
        middle = (fine + coarse) / 2
        fine, coarse = (middle, coarse) if count(middle) > vertices else (fine, middle)
    return coarse


def _object_mesh(
    obj: RoomObject, spacing: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (aligned frame), triangles and textured, lit vertex colours of one object."""
    rotation = np.eye(3)
    rotation[:2, :2] = yaw_rotation(obj.yaw)
    vertices, triangles, normals, offset = [], [], [], 0
    for origin, edge_u, edge_v in _box_faces(obj):
        face_vertices, face_triangles = _grid(origin, edge_u, edge_v, spacing)
        normal = rotation @ np.cross(edge_u, edge_v)
        vertices.append(face_vertices @ rotation.T + obj.center)
        triangles.append(face_triangles + offset)
        normals.append(np.broadcast_to(normal / np.linalg.norm(normal), face_vertices.shape))
        offset += len(face_vertices)
    xyz, normal = np.concatenate(vertices), np.concatenate(normals)
    # Stripes along a random direction plus noise read as wood grain / fabric once JPEG-compressed.
    direction = rng.normal(size=3)
    stripes = 0.08 * np.sin(
        2 * np.pi * (xyz @ (direction / np.linalg.norm(direction))) / rng.uniform(0.04, 0.3) + rng.uniform(0, 2 * np.pi)
    )
    texture = 1.0 + stripes + rng.normal(0.0, 0.035, len(xyz))
    shade = 0.65 + 0.35 * np.abs(normal @ (LIGHT_DIRECTION / np.linalg.norm(LIGHT_DIRECTION)))
    colors = np.clip(obj.color * (shade * texture)[:, None], 0, 255).astype(np.uint8)
    return xyz, np.concatenate(triangles), colors


def _rectangles_overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test of two (4, 2) convex footprints, each grown by ``margin``."""
    for corners in (a, b):
        edges = np.roll(corners, -1, axis=0) - corners
        axes = np.stack([-edges[:, 1], edges[:, 0]], 1)
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        pa, pb = a @ axes.T, b @ axes.T
        if np.any((pa.max(0) + margin < pb.min(0)) | (pb.max(0) + margin < pa.min(0))):
            return False
    return True


def _may_touch(a: RoomObject, b: RoomObject, margin: float) -> bool:
    """False when the footprints are too far apart for `_rectangles_overlap` to find them within ``margin``.

    Within ``margin`` along both of a's edge normals puts the centres at most sqrt(2) * (r_a + r_b + margin)
    apart, r being each footprint's half-diagonal; a cheap, exact pre-filter for crowded rooms."""
    (ax, ay), (bx, by) = a.size[:2].tolist(), b.size[:2].tolist()
    reach = math.sqrt(2) * ((math.hypot(ax, ay) + math.hypot(bx, by)) / 2 + margin) + 1e-9
    return math.dist(a.center[:2].tolist(), b.center[:2].tolist()) <= reach


def _jittered_color(spec: FurnitureSpec, rng: np.random.Generator) -> np.ndarray:
    """The category colour, a little brighter or darker and slightly off-hue, so instances differ."""
    return np.clip(np.array(spec.color) * rng.uniform(0.85, 1.15) + rng.integers(-8, 9, 3), 0, 255).astype(np.uint8)


def _structure(width: float, depth: float, height: float, rng: np.random.Generator) -> list[RoomObject]:
    """Floor and four walls (one-sided, facing into the room, in one paint colour)."""
    floor_color = np.clip(
        rng.choice([(150, 110, 75), (120, 120, 125), (190, 170, 140)]) + rng.integers(-15, 16, 3), 0, 255
    )
    paint = np.array([225, 220, 205]) + rng.integers(-25, 16, 3)
    objects = [
        RoomObject(
            "floor",
            np.array([0.0, 0.0, 0.0]),
            np.array([width, depth, 0.0]),
            0.0,
            floor_color.astype(np.uint8),
            faces=FLOOR_FACES,
        )
    ]
    # (centre xy, length, yaw that turns the wall's local +y into the room)
    for (x, y), length, yaw in (
        ((0, -depth / 2), width, 0.0),
        ((width / 2, 0), depth, np.pi / 2),
        ((0, depth / 2), width, np.pi),
        ((-width / 2, 0), depth, -np.pi / 2),
    ):
        color = np.clip(paint + rng.integers(-6, 7, 3), 0, 255).astype(np.uint8)
        objects.append(
            RoomObject(
                "wall", np.array([x, y, height / 2]), np.array([length, 0.0, height]), yaw, color, faces=WALL_FACES
            )
        )
    return objects


def _inside_room(footprint: np.ndarray, width: float, depth: float) -> bool:
    return bool(np.all(np.abs(footprint) <= np.array([width / 2, depth / 2]) + 1e-6))


def _propose(
    spec: FurnitureSpec,
    size: np.ndarray,
    objects: list[RoomObject],
    width: float,
    depth: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, float, int | None] | None:
    """A candidate (centre, yaw, index of the support/neighbour) for ``spec``, or None if it has no support."""
    if spec.placement == "wall":
        walls = [obj for obj in objects if obj.label == "wall"]
        wall = walls[rng.integers(len(walls))]
        along = rng.uniform(-1, 1) * max(wall.size[0] / 2 - size[0] / 2 - 0.05, 0.0)
        inward = yaw_rotation(wall.yaw) @ np.array([0.0, 1.0])
        tangent = yaw_rotation(wall.yaw) @ np.array([1.0, 0.0])
        xy = wall.center[:2] + along * tangent + inward * (size[1] / 2 + 0.005)
        return np.array([*xy, size[2] / 2]), wall.yaw, None
    if spec.placement == "free":
        xy = rng.uniform(-1, 1, 2) * (np.array([width, depth]) / 2 - 0.4)
        yaw = rng.integers(4) * np.pi / 2 + rng.normal(0, 0.05) if rng.random() < 0.5 else rng.uniform(0, 2 * np.pi)
        return np.array([*xy, size[2] / 2]), float(yaw), None
    candidates = [i for i, obj in enumerate(objects) if obj.label in spec.supports]
    if not candidates:
        return None
    support_index = candidates[rng.integers(len(candidates))]
    support = objects[support_index]
    rotation = yaw_rotation(support.yaw)
    if spec.placement == "on":
        room_left = np.maximum(support.size[:2] / 2 - np.hypot(*size[:2]) / 2, 0.0)
        xy = support.center[:2] + rotation @ (rng.uniform(-1, 1, 2) * room_left)
        return np.array([*xy, support.top + size[2] / 2]), support.yaw + rng.normal(0, 0.15), support_index
    # "beside": in front of one side of the support, turned to face it, touching or up to 8 cm away.
    side = rng.integers(4)
    normal = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]][side], dtype=np.float64)
    tangent = np.array([-normal[1], normal[0]])
    turn = rng.normal(0, 0.1)
    half_reach = size[1] / 2 * abs(np.cos(turn)) + size[0] / 2 * abs(np.sin(turn))
    reach = abs(normal @ support.size[:2]) / 2 + half_reach + rng.uniform(0.0, 0.08)
    lateral = tangent * rng.uniform(-0.3, 0.3) * abs(tangent @ support.size[:2])
    xy = support.center[:2] + rotation @ (normal * reach + lateral)
    return np.array([*xy, size[2] / 2]), float(support.yaw + side * np.pi / 2 + turn), support_index


def _place(
    spec: FurnitureSpec,
    objects: list[RoomObject],
    width: float,
    depth: float,
    rng: np.random.Generator,
    annotated: bool = True,
    attempts: int = 60,
) -> RoomObject | None:
    """Rejection-sample a pose for ``spec`` that stays inside the room and clear of its neighbours."""
    for _ in range(attempts):
        size = rng.uniform(spec.size_min, spec.size_max)
        proposal = _propose(spec, size, objects, width, depth, rng)
        if proposal is None:
            return None
        center, yaw, anchor = proposal
        on = spec.placement == "on"
        candidate = RoomObject(
            spec.label,
            center,
            size,
            yaw,
            _jittered_color(spec, rng),
            annotated=annotated,
            rests_on=anchor if on else None,
        )
        footprint = candidate.footprint()
        # Things on the floor clear the other floor furniture (bar the one they stand beside, which they may
        # touch); things on a support clear the others on it.
        neighbours = [
            obj
            for index, obj in enumerate(objects)
            if obj.label not in STRUCTURE_LABELS
            and (obj.rests_on == anchor if on else obj.rests_on is None and index != anchor)
        ]
        if (on or _inside_room(footprint, width, depth)) and not any(
            _rectangles_overlap(footprint, obj.footprint(), 0.02)
            for obj in neighbours
            if _may_touch(candidate, obj, 0.02)
        ):
            return candidate
    return None


def generate_room(
    rng: np.random.Generator,
    *,
    scene_type: str | None = None,
    spacing: float = 0.12,
    clutter: int = 2,
    extent_scale: float = 1.0,
    annotated_objects: int | None = None,
    vertices: int | None = None,
) -> Room:
    """A furnished room of ``scene_type`` (random if None); ``spacing`` sets the mesh density (furniture x0.6),
    or ``vertices`` does: the mesh is then as fine as it can be with at most that many vertices.

    ``extent_scale`` widens the floor plan. The scene type's furniture list is placed once, or with
    ``annotated_objects`` cycled through until the room holds that many annotated objects (floor and walls
    included; fewer if placements keep failing): a ScanNet-sized room, see
    `g3dlf_data.synth.scannet.REAL_SIZE_ROOM`.
    """
    if scene_type is None:
        scene_type = list(SCENE_TYPES)[rng.integers(len(SCENE_TYPES))]
    (w_lo, w_hi), (d_lo, d_hi), furniture = SCENE_TYPES[scene_type]
    width, depth, height = (
        rng.uniform(w_lo, w_hi) * extent_scale,
        rng.uniform(d_lo, d_hi) * extent_scale,
        rng.uniform(2.4, 2.8),
    )
    objects = _structure(width, depth, height, rng)
    wanted = annotated_objects if annotated_objects is not None else len(objects) + len(furniture)
    tries = len(furniture) if annotated_objects is None else 4 * annotated_objects
    for attempt in range(tries):
        if len(objects) >= wanted:
            break
        # Past the first pass the room is crowded: fewer tries per placement keep a full room quick to fill.
        placed = _place(
            CATALOGUE[furniture[attempt % len(furniture)]],
            objects,
            width,
            depth,
            rng,
            attempts=60 if attempt < len(furniture) else 12,
        )
        if placed is not None:
            objects.append(placed)
    for _ in range(clutter):
        placed = _place(CLUTTER, objects, width, depth, rng, annotated=False)
        if placed is not None:
            objects.append(placed)

    if vertices is not None:
        spacing = _spacing_for(objects, vertices)
    meshes, triangles, colors, vertex_object, offset = [], [], [], [], 0
    for index, obj in enumerate(objects):
        xyz, tris, rgb = _object_mesh(obj, _object_spacing(obj, spacing), rng)
        meshes.append(xyz)
        triangles.append(tris + offset)
        colors.append(rgb)
        vertex_object.append(np.full(len(xyz), index, dtype=np.int32))
        offset += len(xyz)
    return Room(
        scene_type=scene_type,
        width=float(width),
        depth=float(depth),
        height=float(height),
        objects=objects,
        vertices=np.concatenate(meshes),
        triangles=np.concatenate(triangles).astype(np.int32),
        colors=np.concatenate(colors),
        vertex_object=np.concatenate(vertex_object),
    )


class RenderedView:
    """The ray hits of one view; each image is computed from them on first access (so a colour-only or
    depth-only caller pays for nothing else)."""

    def __init__(
        self, hits: dict, shape: tuple[int, int], triangle_colors: np.ndarray, triangle_object: np.ndarray
    ) -> None:
        triangle = hits["primitive_ids"].numpy()
        self._miss = triangle == o3d.t.geometry.RaycastingScene.INVALID_ID
        self._triangle = np.where(self._miss, 0, triangle)
        self._hits = hits
        self._shape = shape
        self._triangle_colors = triangle_colors
        self._triangle_object = triangle_object

    @cached_property
    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 vertex colours interpolated by barycentrics, black where nothing is hit."""
        u, v = self._hits["primitive_uvs"].numpy().T
        corner0, step1, step2 = np.take(self._triangle_colors, self._triangle, axis=1).reshape(3, 3, -1)
        rgb = step1 * u
        rgb += step2 * v
        rgb += corner0
        rgb[:, self._miss] = 0
        return np.ascontiguousarray(np.clip(rgb, 0, 255).astype(np.uint8).T).reshape(*self._shape, 3)

    @cached_property
    def depth(self) -> np.ndarray:
        """(H, W) float32 z-depth in metres, 0 where nothing is hit."""
        depth = self._hits["t_hit"].numpy().copy()
        depth[self._miss] = 0
        return depth.reshape(self._shape)

    @cached_property
    def object_id(self) -> np.ndarray:
        """(H, W) int32 index into Room.objects, NO_OBJECT where nothing is hit."""
        object_id = np.take(self._triangle_object, self._triangle)
        object_id[self._miss] = NO_OBJECT
        return object_id.reshape(self._shape)


class RoomRenderer:
    """Ray-casts a `Room` (the scene is built once and reused for every view)."""

    def __init__(self, room: Room) -> None:
        self.room = room
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(room.vertices.astype(np.float32)), o3d.core.Tensor(room.triangles.astype(np.uint32))
        )
        self._triangle_object = room.vertex_object[room.triangles[:, 0]]
        # Rows: colour at corner 0 (+0.5 to round), then the steps to corners 1 and 2: rgb = c0 + u*d1 + v*d2.
        corners = room.colors[room.triangles].astype(np.float32)
        self._triangle_colors = np.concatenate(
            [corners[:, 0] + 0.5, corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]], 1
        ).T.copy()
        self._pixel_rays: dict[Intrinsics, np.ndarray] = {}
        self._threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)

    def render(self, intrinsics: Intrinsics, camera_to_world: np.ndarray) -> RenderedView:
        """Cast one ray per pixel centre; rays have camera z = 1, so the hit distance is the z-depth."""
        if intrinsics not in self._pixel_rays:
            self._pixel_rays[intrinsics] = pixel_rays(intrinsics).reshape(-1, 3)[:, :2].T.astype(np.float32)
        x, y = self._pixel_rays[intrinsics]
        rotation = camera_to_world[:3, :3].astype(np.float32)
        rays = np.empty((len(x), 6), dtype=np.float32)
        rays[:, :3] = camera_to_world[:3, 3]
        # Column by column rather than a matmul: BLAS threads left spinning after one halve the ray caster's speed.
        for axis in range(3):
            direction = x * rotation[axis, 0]
            direction += y * rotation[axis, 1]
            direction += rotation[axis, 2]
            rays[:, 3 + axis] = direction
        hits = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self._threads)
        return RenderedView(hits, (intrinsics.height, intrinsics.width), self._triangle_colors, self._triangle_object)


def look_at(positions: np.ndarray, targets: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(F, 4, 4) OpenCV camera_to_world poses looking from ``positions`` at ``targets`` with z up, rolled by
    ``roll``."""
    forward = targets - positions
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    cos, sin = np.cos(roll)[:, None], np.sin(roll)[:, None]
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    poses[:, :3, 0] = cos * right + sin * down
    poses[:, :3, 1] = cos * down - sin * right
    poses[:, :3, 2] = forward
    poses[:, :3, 3] = positions
    return poses


def _trajectory_keys(
    room: Room, count: int, heights: tuple[float, float], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray] | None:
    """Key positions in free space (ordered around the room so the path loops) and a look-at target for
    each; None when too few free positions turned up."""
    tall = [obj for obj in room.objects if obj.label not in STRUCTURE_LABELS and obj.top > heights[0] - 0.3]
    limit = np.array([room.width, room.depth]) / 2 - 0.6
    candidates = np.column_stack([rng.uniform(-1, 1, (256, 2)) * limit, np.full(256, heights[0])])
    free = np.all([obj.distance(candidates) > 0.4 for obj in tall], axis=0) if tall else np.ones(len(candidates), bool)
    if free.sum() < count:
        return None
    positions = candidates[free][:count]
    positions[:, 2] = rng.uniform(*heights, count)
    positions = positions[np.argsort(np.arctan2(positions[:, 1], positions[:, 0]))]
    furniture = [obj for obj in room.objects if obj.label not in STRUCTURE_LABELS]
    targets = []
    for position in positions:
        for _ in range(20):
            if furniture and rng.random() < 0.75:
                target = furniture[rng.integers(len(furniture))].center + rng.normal(0, 0.15, 3)
            else:
                target = np.array([*(rng.uniform(-0.5, 0.5, 2) * [room.width, room.depth]), rng.uniform(0.3, 1.5)])
            if np.linalg.norm((target - position)[:2]) > 1.2:
                break
        targets.append(target)
    return positions, np.array(targets)


def scan_trajectory(
    room: Room, frames: int, rng: np.random.Generator, *, heights: tuple[float, float] = (1.2, 1.6), attempts: int = 50
) -> np.ndarray:
    """(frames, 4, 4) OpenCV camera_to_world poses (aligned frame) of a smooth hand-held loop through the room.

    Key poses are splined (periodic cubic) so consecutive frames move a little; a path that would pass
    through furniture or look straight up/down is redrawn.
    """
    furniture = [obj for obj in room.objects if obj.label not in STRUCTURE_LABELS]
    keys = max(5, min(24, frames // 8))
    for _ in range(attempts):
        drawn = _trajectory_keys(room, keys, heights, rng)
        if drawn is None:
            continue
        positions, targets = drawn
        roll = rng.normal(0, 0.05, keys)
        knots = np.linspace(0.0, 1.0, keys + 1)
        samples = np.arange(frames) / frames
        splined = [
            CubicSpline(knots, np.concatenate([values, values[:1]]), bc_type="periodic")(samples)
            for values in (positions, targets, roll)
        ]
        path, looked_at, rolled = splined
        path[:, :2] = np.clip(
            path[:, :2], -np.array([room.width, room.depth]) / 2 + 0.3, np.array([room.width, room.depth]) / 2 - 0.3
        )
        forward = looked_at - path
        steep = np.abs(forward[:, 2]) > 0.85 * np.linalg.norm(forward, axis=1)
        blocked = any((obj.distance(path) < 0.15).any() for obj in furniture)
        if not steep.any() and not blocked and np.linalg.norm(forward, axis=1).min() > 0.5:
            return look_at(path, looked_at, rolled)
    raise RuntimeError(
        f"no collision-free camera path found in a {room.width:.1f} x {room.depth:.1f} m {room.scene_type} after "
        f"{attempts} tries"
    )
