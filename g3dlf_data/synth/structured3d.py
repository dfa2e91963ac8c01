"""Synthetic Structured3D in the release's own layout and encodings (docs/dataset-formats.md §2 and §6).

In: a few sizes and a seed. Out: ``<out>/Structured3D/scene_%05d/{annotation_3d.json, bbox_3d.json,
2D_rendering/<roomID>/{panorama,perspective}/...}`` plus ``<out>/metadata/labelids.txt`` (and
``errata.txt`` when asked), and a `SynthStructured3D` with the ground truth.

Each room is a box (floor, ceiling, four walls) holding a few furniture boxes, some rotated about z,
all in millimetres in a z-up world. Every view is rendered by ray casting (open3d ``RaycastingScene``)
so that depth, instance and semantic images agree with ``camera_pose.txt`` / ``camera_xyz.txt`` and
with ``bbox_3d.json``:
- perspective depth is z-depth (rays have unit camera-z), panorama depth is range along the ray;
- ``semantic.png`` is a palette-mode PNG over the ScanNet NYU40 palette; ``instance.png`` is uint16
  with 65535 for walls, floor, ceiling and misses; ``depth.png`` is uint16 mm, 0 = no hit;
- ``rgb_rawlight.png`` is RGBA (alpha 255), as a reader must drop alpha; ``albedo.png`` is RGB and
  ``normal.png`` stores 128·(1 + n) of the world normal;
- perspective cameras follow the release's conventions: eye in mm, a view direction and an up vector
  that are not unit length (and the up is not orthogonal to a tilted view), half-angle FOVs;
- pinhole pixels use K with cx = w/2, cy = h/2 and pixel index = pixel coordinate (the dataset's own
  projection code); panorama pixels are centred at (col + 0.5, row + 0.5) on the equirectangular
  mapping of §2.3 (image centre looks along +y).
Perspective views have no ``simple/`` folder and ``instance.png`` exists only under ``full/``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from g3dlf_data.scan.geometry import equirect_rays
from g3dlf_data.scan.labels import LABELIDS_SPELLING, NYU40_CLASSES, NYU40_PALETTE

WALL, FLOOR, CEILING = 1, 2, 22
FURNITURE_CLASSES = (
    3,
    4,
    5,
    6,
    7,
    14,
    17,
    32,
    35,
    39,
)  # cabinet, bed, chair, sofa, table, desk, dresser, night stand, lamp, otherfurniture
ROOM_TYPES = ("living room", "kitchen", "bedroom", "bathroom", "study", "office")
BACKGROUND = 65535
ROOM_HEIGHT_MM = (2600.0, 3000.0)
ROOM_SIZE_MM = (4000.0, 5500.0)
ROOM_GAP_MM = 240.0  # wall thickness between neighbouring rooms
EYE_HEIGHT_MM = (1300.0, 1600.0)  # above every furniture top, so no camera sits inside an object
FURNITURE_HALF_MM = (250.0, 500.0)
FURNITURE_HEIGHT_MM = (400.0, 1100.0)
PERSPECTIVE_XFOV = 0.6981  # half-angle, radians (~40 degrees)

_BOX_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
_BOX_FACES = np.array(
    [  # outward-wound triangles over _BOX_SIGNS corners
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ],
    dtype=np.uint32,
)


@dataclass(frozen=True)
class SynthObject:
    """A furniture box: its bbox_3d ID (= instance id), NYU40 id, room and axis-aligned bounds in metres."""

    instance_id: int
    nyu40_id: int
    room_id: int
    aabb_min: np.ndarray
    aabb_max: np.ndarray


@dataclass(frozen=True)
class SynthView:
    """One rendered ``full`` view and its true pose (OpenCV camera_to_world for pinhole, metres)."""

    room_id: int
    kind: str  # "panorama" | "perspective"
    folder: Path
    camera_to_world: np.ndarray
    width: int
    height: int


@dataclass
class SynthRoom:
    room_id: int
    room_type: str
    bounds_min: np.ndarray  # metres
    bounds_max: np.ndarray
    views: list[SynthView] = field(default_factory=list)


@dataclass
class SynthScene:
    scene_id: str
    folder: Path
    rooms: list[SynthRoom]
    objects: list[SynthObject]


@dataclass
class SynthStructured3D:
    """What was written: ``root`` is the ``Structured3D/`` folder, ``metadata`` its sibling."""

    root: Path
    metadata: Path
    scenes: list[SynthScene]
    errata_path: Path | None = None
    errata_scenes: list[str] = field(default_factory=list)
    errata_rooms: list[tuple[str, int]] = field(default_factory=list)


@dataclass
class _Mesh:
    """Triangles with per-triangle labels and colours (mm)."""

    vertices: list[np.ndarray] = field(default_factory=list)
    faces: list[np.ndarray] = field(default_factory=list)
    semantic: list[np.ndarray] = field(default_factory=list)
    instance: list[np.ndarray] = field(default_factory=list)
    albedo: list[np.ndarray] = field(default_factory=list)
    furniture: list[np.ndarray] = field(default_factory=list)

    def add_box(
        self, corners: np.ndarray, semantic: np.ndarray, instance: int, albedo: np.ndarray, furniture: bool
    ) -> None:
        offset = sum(len(v) for v in self.vertices)
        self.vertices.append(corners)
        self.faces.append(_BOX_FACES + offset)
        self.semantic.append(np.broadcast_to(semantic, len(_BOX_FACES)))
        self.instance.append(np.full(len(_BOX_FACES), instance))
        self.albedo.append(np.broadcast_to(albedo, (len(_BOX_FACES), 3)))
        self.furniture.append(np.full(len(_BOX_FACES), furniture))

    def raycaster(self, with_furniture: bool):
        """A RaycastingScene over the shell (and furniture) plus the per-triangle label arrays."""
        import open3d as o3d

        keep = np.concatenate(self.furniture) <= with_furniture
        faces = np.concatenate(self.faces)[keep]
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.concatenate(self.vertices).astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
        )
        labels = {name: np.concatenate(getattr(self, name))[keep] for name in ("semantic", "instance", "albedo")}
        return scene, labels


def _box_corners(centre: np.ndarray, half: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Corners of a box rotated by ``yaw`` about z, and its basis (rows = axes)."""
    c, s = np.cos(yaw), np.sin(yaw)
    basis = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return centre + (_BOX_SIGNS * half) @ basis, basis


def _shell_semantics() -> np.ndarray:
    """NYU40 id per _BOX_FACES triangle of the room box: z- face floor, z+ face ceiling, the rest walls."""
    corners_z = _BOX_SIGNS[_BOX_FACES][:, :, 2]
    return np.where((corners_z == -1).all(1), FLOOR, np.where((corners_z == 1).all(1), CEILING, WALL))


def _png_rgb(image: np.ndarray, alpha: bool = False) -> bytes:
    import cv2

    bgr = image[:, :, ::-1]
    if alpha:
        bgr = np.concatenate([bgr, np.full(image.shape[:2] + (1,), 255, np.uint8)], axis=2)
    return cv2.imencode(".png", np.ascontiguousarray(bgr))[1].tobytes()


def _png_u16(image: np.ndarray) -> bytes:
    import cv2

    return cv2.imencode(".png", np.ascontiguousarray(image, dtype=np.uint16))[1].tobytes()


def palette_png(ids: np.ndarray) -> bytes:
    """A palette-mode (P) PNG of NYU40 ids over the NYU40 palette, as the release stores semantic.png."""
    from PIL import Image

    image = Image.fromarray(np.ascontiguousarray(ids, dtype=np.uint8), mode="P")
    palette = np.zeros((256, 3), np.uint8)
    palette[: len(NYU40_PALETTE)] = NYU40_PALETTE
    image.putpalette(palette.reshape(-1).tolist())
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def _render(mesh: _Mesh, origins: np.ndarray, directions: np.ndarray, with_furniture: bool) -> dict[str, np.ndarray]:
    """Cast (H, W) rays; depth is t_hit in units of the direction length (mm for our directions)."""
    scene, labels = mesh.raycaster(with_furniture)
    shape = directions.shape[:2]
    rays = np.concatenate([np.broadcast_to(origins, directions.shape), directions], axis=-1).reshape(-1, 6)
    hits = scene.cast_rays(np.ascontiguousarray(rays, dtype=np.float32))
    t_hit = hits["t_hit"].numpy()
    hit = np.isfinite(t_hit)
    triangle = np.where(hit, hits["primitive_ids"].numpy(), 0).astype(np.int64)
    unit_directions = directions.reshape(-1, 3) / np.linalg.norm(directions.reshape(-1, 3), axis=1, keepdims=True)
    facing = (hits["primitive_normals"].numpy() * unit_directions).sum(1)
    normals = hits["primitive_normals"].numpy() * -np.sign(facing)[:, None]  # turned towards the camera
    shading = 0.55 + 0.45 * np.abs(facing)
    depth = np.where(hit, np.rint(np.where(hit, t_hit, 0)), 0)
    depth = np.where(depth <= 65535, depth, 0)
    albedo = np.where(hit[:, None], labels["albedo"][triangle], 0).astype(np.uint8)
    return {
        "depth": depth.astype(np.uint16).reshape(shape),
        "semantic": np.where(hit, labels["semantic"][triangle], 0).astype(np.uint8).reshape(shape),
        "instance": np.where(hit, labels["instance"][triangle], BACKGROUND).astype(np.uint16).reshape(shape),
        "albedo": albedo.reshape(shape + (3,)),
        "rgb": np.clip(albedo * shading[:, None], 0, 255).astype(np.uint8).reshape(shape + (3,)),
        "normal": np.clip(np.rint(128 * (1 + normals)), 0, 255).astype(np.uint8).reshape(shape + (3,)),
    }


def _write_images(folder: Path, render: dict[str, np.ndarray], instance: bool, lights: bool) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "rgb_rawlight.png").write_bytes(_png_rgb(render["rgb"], alpha=True))
    if lights:
        tints = {"coldlight": (0.9, 0.95, 1.0), "warmlight": (1.0, 0.93, 0.85)}
        for name, tint in tints.items():
            (folder / f"rgb_{name}.png").write_bytes(
                _png_rgb(np.clip(render["rgb"] * np.array(tint), 0, 255).astype(np.uint8), alpha=True)
            )
    (folder / "semantic.png").write_bytes(palette_png(render["semantic"]))
    (folder / "depth.png").write_bytes(_png_u16(render["depth"]))
    (folder / "albedo.png").write_bytes(_png_rgb(render["albedo"]))
    (folder / "normal.png").write_bytes(_png_rgb(render["normal"]))
    if instance:
        (folder / "instance.png").write_bytes(_png_u16(render["instance"]))


def _equirect_pixel(points: np.ndarray, camera: np.ndarray, width: int, height: int) -> np.ndarray:
    """(col, row) of world points in a panorama at ``camera`` (§2.3 mapping)."""
    d = points - camera
    lon = np.arctan2(d[:, 0], d[:, 1])
    lat = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    return np.stack([(lon / (2 * np.pi) + 0.5) * width - 0.5, (0.5 - lat / np.pi) * height - 0.5], axis=1)


def _look_at(eye: np.ndarray, toward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World->camera rows (x right, y down, z forward) of a camera looking along ``toward``."""
    forward = toward / np.linalg.norm(toward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(forward, right), forward])


def _room_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 8 corners of a room box, in _BOX_SIGNS order."""
    return lo + (_BOX_SIGNS + 1) / 2 * (hi - lo)


def _room_planes(lo: np.ndarray, hi: np.ndarray) -> list[tuple[int, int, str, np.ndarray, np.ndarray]]:
    """(axis, side, type, normal into the room, a point) for the room's six planes."""
    planes = []
    for axis in range(3):
        for side in (-1, 1):
            normal = np.zeros(3)
            normal[axis] = -side  # points into the empty space, as annotation_3d's normals do
            plane_type = "wall" if axis < 2 else ("floor" if side == -1 else "ceiling")
            planes.append((axis, side, plane_type, normal, lo if side == -1 else hi))
    return planes


def _room_annotation(room_id: int, room_type: str, lo: np.ndarray, hi: np.ndarray, annotation: dict) -> None:
    """Append the room's junctions, lines, planes and semantics entry to annotation_3d (mm)."""
    junction_base, line_base = len(annotation["junctions"]), len(annotation["lines"])
    corners = _room_corners(lo, hi)
    for index, corner in enumerate(corners):
        annotation["junctions"].append({"ID": junction_base + index, "coordinate": corner.round(3).tolist()})
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.abs(_BOX_SIGNS[a] - _BOX_SIGNS[b]).sum() == 2]
    for index, (a, b) in enumerate(edges):
        annotation["lines"].append(
            {
                "ID": line_base + index,
                "point": corners[a].round(3).tolist(),
                "direction": (corners[b] - corners[a]).round(3).tolist(),
            }
        )
    annotation["_line_junctions"].extend([(junction_base + a, junction_base + b) for a, b in edges])
    plane_ids = []
    for axis, side, plane_type, normal, point in _room_planes(lo, hi):
        plane_id = len(annotation["planes"])
        annotation["planes"].append(
            {"ID": plane_id, "type": plane_type, "normal": normal.tolist(), "offset": float(-normal @ point)}
        )
        on_plane = [
            line_base + i
            for i, (a, b) in enumerate(edges)
            if _BOX_SIGNS[a][axis] == side and _BOX_SIGNS[b][axis] == side
        ]
        annotation["_plane_lines"].append(on_plane)
        plane_ids.append(plane_id)
    annotation["semantics"].append({"ID": room_id, "type": room_type, "planeID": plane_ids})


def _finish_annotation(annotation: dict) -> dict:
    """Turn the collected incidences into planeLineMatrix / lineJunctionMatrix (0/1 lists)."""
    plane_lines = np.zeros((len(annotation["planes"]), len(annotation["lines"])), np.int64)
    for plane, lines in enumerate(annotation.pop("_plane_lines")):
        plane_lines[plane, lines] = 1
    line_junctions = np.zeros((len(annotation["lines"]), len(annotation["junctions"])), np.int64)
    for line, (a, b) in enumerate(annotation.pop("_line_junctions")):
        line_junctions[line, [a, b]] = 1
    return {
        **annotation,
        "planeLineMatrix": plane_lines.tolist(),
        "lineJunctionMatrix": line_junctions.tolist(),
        "cuboids": [],
        "manhattan": [],
    }


def _perspective_layout(
    lo: np.ndarray,
    hi: np.ndarray,
    world_to_camera: np.ndarray,
    eye: np.ndarray,
    k: np.ndarray,
    width: int,
    height: int,
    junction_base: int,
) -> dict:
    """layout.json: the room corners' pixels and the six room planes in camera coordinates."""
    corners = _room_corners(lo, hi)
    camera_points = (corners - eye) @ world_to_camera.T
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = camera_points @ k.T
        pixels = pixels[:, :2] / pixels[:, 2:3]
    visible = (
        (camera_points[:, 2] > 0)
        & (pixels[:, 0] >= 0)
        & (pixels[:, 0] < width)
        & (pixels[:, 1] >= 0)
        & (pixels[:, 1] < height)
    )
    junctions = [
        {
            "ID": junction_base + i,
            "coordinate": np.nan_to_num(pixels[i]).round().astype(int).tolist(),
            "isvisible": bool(visible[i]),
        }
        for i in range(len(corners))
    ]
    planes = []
    for _, _, plane_type, normal, point in _room_planes(lo, hi):
        camera_normal = world_to_camera @ normal
        planes.append(
            {
                "ID": len(planes),
                "visible_mask": [],
                "amodal_mask": [],
                "normal": camera_normal.round(6).tolist(),
                "offset": float(-camera_normal @ (world_to_camera @ (point - eye))),
                "type": plane_type,
            }
        )
    return {"junctions": junctions, "planes": planes}


@dataclass(frozen=True)
class _Pinhole:
    """The perspective camera model shared by every view: size, K and camera rays with unit z."""

    width: int
    height: int
    yfov: float
    k: np.ndarray
    rays: np.ndarray  # (H, W, 3)

    @classmethod
    def of_size(cls, width: int, height: int) -> _Pinhole:
        yfov = float(np.round(np.arctan(np.tan(PERSPECTIVE_XFOV) * height / width), 6))
        k = np.array(
            [
                [width / 2 / np.tan(PERSPECTIVE_XFOV), 0, width / 2],
                [0, height / 2 / np.tan(yfov), height / 2],
                [0, 0, 1],
            ]
        )
        cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        return cls(width, height, yfov, k, np.stack([cols, rows, np.ones_like(cols)], -1) @ np.linalg.inv(k).T)


def _furnish(
    mesh: _Mesh, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, room_id: int, count: int, boxes: list[dict]
) -> list[SynthObject]:
    """Put ``count`` furniture boxes into the room's corners; appends their bbox_3d entries to ``boxes``."""
    objects = []
    for corner in range(count):
        half = np.array(
            [rng.uniform(*FURNITURE_HALF_MM), rng.uniform(*FURNITURE_HALF_MM), rng.uniform(*FURNITURE_HEIGHT_MM) / 2]
        ).round()
        yaw = float(rng.choice([0.0, 0.35]))
        reach = np.hypot(half[0], half[1]) + 100.0  # clear of the walls whatever the yaw
        centre = np.array(
            [hi[0] - reach if corner & 1 else lo[0] + reach, hi[1] - reach if corner & 2 else lo[1] + reach, half[2]]
        )
        corners, basis = _box_corners(centre, half, yaw)
        instance_id = len(boxes)  # 0, 1, 2, ... across the scene: 0 is an object, not background
        nyu40_id = int(rng.choice(FURNITURE_CLASSES))
        mesh.add_box(
            corners, np.array(nyu40_id), instance_id, rng.integers(40, 230, 3).astype(np.uint8), furniture=True
        )
        boxes.append(
            {
                "ID": instance_id,
                "basis": basis.round(6).tolist(),
                "coeffs": half.tolist(),
                "centroid": centre.round(3).tolist(),
            }
        )
        objects.append(SynthObject(instance_id, nyu40_id, room_id, corners.min(0) / 1000, corners.max(0) / 1000))
    return objects


def _write_panorama(
    room_dir: Path,
    mesh: _Mesh,
    camera: np.ndarray,
    size: tuple[int, int],
    configurations: list[tuple[str, bool]],
    lo: np.ndarray,
    hi: np.ndarray,
) -> SynthView:
    width, height = size
    directions = equirect_rays(width, height)  # unit length: t_hit is the range
    for configuration, with_furniture in configurations:
        _write_images(
            room_dir / "panorama" / configuration,
            _render(mesh, camera, directions, with_furniture),
            with_furniture,
            lights=True,
        )
    (room_dir / "panorama" / "camera_xyz.txt").write_text(" ".join(f"{v:.10g}" for v in camera), encoding="utf-8")
    layout = _equirect_pixel(_room_corners(lo, hi), camera, width, height)
    order = np.lexsort((layout[:, 1], layout[:, 0]))  # left to right, ceiling before floor
    (room_dir / "panorama" / "layout.txt").write_text(
        "".join(f"{c:.0f} {r:.0f}\n" for c, r in layout[order]), encoding="utf-8"
    )
    to_world = np.eye(4)
    to_world[:3, 3] = camera / 1000
    return SynthView(int(room_dir.name), "panorama", room_dir / "panorama" / "full", to_world, width, height)


def _write_perspective(
    folder: Path,
    mesh: _Mesh,
    eye: np.ndarray,
    toward: np.ndarray,
    pinhole: _Pinhole,
    configurations: list[tuple[str, bool]],
    lo: np.ndarray,
    hi: np.ndarray,
    junction_base: int,
) -> SynthView:
    """Render one position into ``perspective/<configuration>/<position>`` for each configuration."""
    up = np.array([0.0, 0.0, 1.0])  # not orthogonal to a tilted view direction, as a reader must allow
    world_to_camera = _look_at(eye, toward, up)
    directions = pinhole.rays @ world_to_camera  # world directions with unit camera-z: t_hit is z-depth
    pose = " ".join(f"{v:.10g}" for v in [*eye, *toward, *up, PERSPECTIVE_XFOV, pinhole.yfov, 1])
    layout = json.dumps(
        _perspective_layout(lo, hi, world_to_camera, eye, pinhole.k, pinhole.width, pinhole.height, junction_base)
    )
    for configuration, with_furniture in configurations:
        target = folder.parent.parent / configuration / folder.name
        _write_images(target, _render(mesh, eye, directions, with_furniture), with_furniture, lights=False)
        (target / "camera_pose.txt").write_text(pose, encoding="utf-8")
        (target / "layout.json").write_text(layout, encoding="utf-8")
    to_world = np.eye(4)
    to_world[:3, :3] = world_to_camera.T
    to_world[:3, 3] = eye / 1000
    return SynthView(int(folder.parents[2].name), "perspective", folder, to_world, pinhole.width, pinhole.height)


def _write_errata(result: SynthStructured3D) -> None:
    """List the first scene's last room and (with two or more scenes) the last scene, in the release's spelling."""
    first = result.scenes[0]
    result.errata_rooms = [(first.scene_id, first.rooms[-1].room_id)]
    result.errata_scenes = [result.scenes[-1].scene_id] if len(result.scenes) > 1 else []
    lines = [
        "# invalid scene",
        *result.errata_scenes,
        "# self-intersection layout",
        *(f"{s}_room_{r}" for s, r in result.errata_rooms),
    ]
    result.errata_path = result.metadata / "errata.txt"
    result.errata_path.write_text("\n".join(lines), encoding="utf-8")


def write_structured3d(
    out: Path,
    *,
    scenes: int = 1,
    rooms: int = 2,
    views_per_room: int = 3,
    objects_per_room: int = 3,
    size: tuple[int, int] = (160, 90),
    panorama_size: tuple[int, int] = (128, 64),
    panorama: bool = True,
    empty: bool = False,
    errata: bool = False,
    first_scene: int = 0,
    seed: int = 0,
) -> SynthStructured3D:
    """Write a small synthetic release under ``out`` and return its ground truth.

    ``empty`` also writes the furniture-free ``empty/`` configuration (no instance.png there).
    ``errata`` writes metadata/errata.txt listing the last room of the first scene and, with two or
    more scenes, the last scene as invalid.
    """
    if not 1 <= objects_per_room <= 4:
        raise ValueError("objects_per_room must be 1..4 (one furniture box per room corner)")
    rng = np.random.default_rng(seed)
    out = Path(out)
    result = SynthStructured3D(out / "Structured3D", out / "metadata", [])
    result.metadata.mkdir(parents=True, exist_ok=True)
    names = {**NYU40_CLASSES, **LABELIDS_SPELLING}
    (result.metadata / "labelids.txt").write_text(
        "\n".join(f"{i}\t{names[i]}" for i in sorted(names)), encoding="utf-8"
    )
    pinhole = _Pinhole.of_size(*size)
    configurations = [("full", True)] + ([("empty", False)] if empty else [])
    shell_semantics = _shell_semantics()
    shell_colours = np.select(
        [shell_semantics[:, None] == FLOOR, shell_semantics[:, None] == CEILING],
        [(150, 110, 70), (240, 240, 240)],
        (200, 196, 188),
    ).astype(np.uint8)
    room_ids = rng.choice(np.arange(100, 1_000_000), size=scenes * rooms, replace=False)
    for scene_index, scene_number in enumerate(range(first_scene, first_scene + scenes)):
        scene_id = f"scene_{scene_number:05d}"
        scene_dir = result.root / scene_id
        annotation: dict = {
            "junctions": [],
            "lines": [],
            "planes": [],
            "semantics": [],
            "_plane_lines": [],
            "_line_junctions": [],
        }
        boxes: list[dict] = []
        scene = SynthScene(scene_id, scene_dir, [], [])
        x_start = 0.0
        for room_id in room_ids[scene_index * rooms : (scene_index + 1) * rooms].tolist():
            lo = np.array([x_start, 0.0, 0.0])
            hi = (
                lo
                + np.array(
                    [rng.uniform(*ROOM_SIZE_MM), rng.uniform(*ROOM_SIZE_MM), rng.uniform(*ROOM_HEIGHT_MM)]
                ).round()
            )
            x_start = hi[0] + ROOM_GAP_MM
            room = SynthRoom(room_id, ROOM_TYPES[int(rng.integers(len(ROOM_TYPES)))], lo / 1000, hi / 1000)
            junction_base = len(annotation["junctions"])
            _room_annotation(room_id, room.room_type, lo, hi, annotation)
            mesh = _Mesh()
            mesh.add_box(_room_corners(lo, hi), shell_semantics, BACKGROUND, shell_colours, furniture=False)
            objects = _furnish(mesh, rng, lo, hi, room_id, objects_per_room, boxes)
            room_dir = scene_dir / "2D_rendering" / str(room_id)
            middle = (lo + hi) / 2
            if panorama:
                camera = np.r_[middle[:2] + rng.uniform(-300, 300, 2), rng.uniform(*EYE_HEIGHT_MM)].round(3)
                room.views.append(_write_panorama(room_dir, mesh, camera, panorama_size, configurations, lo, hi))
            for position in range(views_per_room):
                eye = np.r_[middle[:2] + rng.uniform(-300, 300, 2), rng.uniform(*EYE_HEIGHT_MM)].round(1)
                looked_at = objects[position % len(objects)]
                target = (looked_at.aabb_min + looked_at.aabb_max) / 2 * 1000 + np.r_[rng.uniform(-200, 200, 2), 0.0]
                toward = (target - eye).round(1)  # mm long, not unit
                folder = room_dir / "perspective" / "full" / str(position)
                room.views.append(
                    _write_perspective(folder, mesh, eye, toward, pinhole, configurations, lo, hi, junction_base)
                )
            scene.rooms.append(room)
            scene.objects.extend(objects)
        (scene_dir / "annotation_3d.json").write_text(json.dumps(_finish_annotation(annotation)), encoding="utf-8")
        (scene_dir / "bbox_3d.json").write_text(json.dumps(boxes), encoding="utf-8")
        result.scenes.append(scene)
    if errata:
        _write_errata(result)
    return result
