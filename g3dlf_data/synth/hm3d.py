"""Synthetic HM3D-Semantics v0.2 scenes in the release's on-disk format, for tests, benchmarks and demos.

In: an output folder, a scene count and a seed. Out, per scene dir ``%05d-<11-char id>``:
``<id>.glb`` (JPEG-textured RGB mesh), ``<id>.semantic.glb`` (flat per-object colour texture, unlit,
NEAREST sampler, black texels = unknown) and ``<id>.semantic.txt``; plus a Z-up
``hm3d_annotated_basis.scene_dataset_config.json``. Returns the ground truth (`SynthHM3D`).

Layouts (``layout=``):
- ``"flat"``: ``<out>/<dir>/{<id>.glb, <id>.semantic.glb, <id>.semantic.txt}``.
- ``"release"``: ``<out>/hm3d-<split>-glb-v0.2/<dir>/<id>.glb`` and
  ``<out>/hm3d-<split>-semantic-annots-v0.2/<dir>/<id>.semantic.{glb,txt}``.

The house (Z-up metres, floor at z = 0): two rooms (region 0: 4 x 4 m, region 1: 3 x 4 m, 2.6 m
high) split by a wall with a door gap, furniture boxes, and the awkward cases readers must get
right: a rug that exists only in the semantic texture (one floor quad carries two objects, so
per-vertex colour sampling gets it wrong), a black (unknown) ceiling, a box painted in a colour
the .txt does not list, a .txt object without any surface, a category with a comma and a hex
written without its leading zero. Meshes are stored Y-up (habitat's p = (x, z, -y)) under node
transforms that rotate them back to the declared Z-up frame, so only a reader that bakes the node
graph sees the house upright. The RGB mesh is subdivided (other topology than the semantic mesh)
and split over two nodes with two textures.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# habitat's rotation from the Z-up asset frame to its Y-up world: p_hab = (x, z, -y)
ZUP_TO_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
HOUSE_HEIGHT = 2.6
CELL_INNER = 16  # semantic texels per object cell side, plus a 1-texel border of the same colour
CELL = CELL_INNER + 2
ATLAS_COLUMNS = 6
RGB_TEXELS_PER_SEMANTIC_TEXEL = 4
RUG_TEXELS = (4, 12)  # rug block inside the room-0 floor cell, [start, stop) in inner texels (cols and rows)
SHORT_HEX_COLOR = (0x0A, 0x0B, 0x0C)
GL_NEAREST = 9728
GL_CLAMP_TO_EDGE = 33071
ID_ALPHABET = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"))


@dataclass
class SynthObject:
    """One semantic object: its id and colour as written, and its AABB in the Z-up asset frame."""

    instance_id: int
    category: str
    region: int
    color: tuple[int, int, int]
    aabb_min: np.ndarray
    aabb_max: np.ndarray
    in_txt: bool = True  # listed in semantic.txt
    has_surface: bool = True  # painted somewhere in semantic.glb


@dataclass
class SynthHM3DScene:
    scene_id: str  # the scene dir name, "%05d-<id>"
    hm3d_id: str
    split: str
    glb: Path
    semantic_glb: Path
    semantic_txt: Path
    objects: list[SynthObject]
    floor_z: float = 0.0
    ceiling_z: float = HOUSE_HEIGHT
    house_min: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0]))
    house_max: np.ndarray = field(default_factory=lambda: np.array([7.0, 4.0, HOUSE_HEIGHT]))
    rgb_faces: int = 0
    semantic_faces: int = 0

    def object(self, category: str) -> SynthObject:
        return next(o for o in self.objects if o.category == category)


@dataclass
class SynthHM3D:
    root: Path
    scenes: list[SynthHM3DScene]
    dataset_config: Path


@dataclass
class _Quad:
    """A rectangle (4 corners counter-clockwise seen from its front) painted with one cell."""

    corners: np.ndarray  # (4, 3)
    cell: int  # atlas cell index
    part: str  # "structure" | "furniture": which RGB node/texture it goes to


def _split_of(number: int) -> str:
    return "train" if number < 800 else "val" if number < 900 else "test"


def write_hm3d(
    out: Path,
    *,
    scenes: int = 1,
    seed: int = 0,
    first_number: int = 800,
    layout: str = "flat",
    rgb_subdivisions: int = 1,
    crlf: bool = False,
) -> SynthHM3D:
    """Write ``scenes`` synthetic HM3D scenes numbered from ``first_number`` (800 = val) under ``out``.

    ``rgb_subdivisions`` splits every RGB triangle into 4 that many times (6 gives ~475k triangles
    for benchmarks); ``crlf`` writes the .txt with Windows line endings.
    """
    if layout not in ("flat", "release"):
        raise ValueError(f"layout must be 'flat' or 'release', not {layout!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    written = [
        _write_scene(out, first_number + index, rng, layout=layout, rgb_subdivisions=rgb_subdivisions, crlf=crlf)
        for index in range(scenes)
    ]
    config = out / "hm3d_annotated_basis.scene_dataset_config.json"
    config.write_text(json.dumps(_dataset_config(), indent=2) + "\n")
    return SynthHM3D(out, written, config)


def _write_scene(
    out: Path, number: int, rng: np.random.Generator, *, layout: str, rgb_subdivisions: int, crlf: bool
) -> SynthHM3DScene:
    hm3d_id = "".join(rng.choice(ID_ALPHABET, 11))
    scene_id = f"{number:05d}-{hm3d_id}"
    split = _split_of(number)
    if layout == "flat":
        rgb_dir = semantic_dir = out / scene_id
    else:
        rgb_dir = out / f"hm3d-{split}-glb-v0.2" / scene_id
        semantic_dir = out / f"hm3d-{split}-semantic-annots-v0.2" / scene_id
    rgb_dir.mkdir(parents=True, exist_ok=True)
    semantic_dir.mkdir(parents=True, exist_ok=True)

    objects, quads, rug_cell = _house(rng)
    semantic_atlas, cell_origin = _semantic_atlas(objects, rug_cell)
    uv_of_cell = _cell_uvs(cell_origin, semantic_atlas.shape)

    scene = SynthHM3DScene(
        scene_id,
        hm3d_id,
        split,
        rgb_dir / f"{hm3d_id}.glb",
        semantic_dir / f"{hm3d_id}.semantic.glb",
        semantic_dir / f"{hm3d_id}.semantic.txt",
        objects,
    )
    semantic_mesh = _mesh_of(quads, uv_of_cell)
    scene.semantic_faces = len(semantic_mesh[1])
    semantic_translation = np.array([0.7, -0.3, 0.2])
    scene.semantic_glb.write_bytes(_semantic_glb(semantic_mesh, semantic_atlas, semantic_translation))

    rgb_nodes = []
    for part_index, part in enumerate(("structure", "furniture")):
        vertices, faces, uvs = _subdivided(_mesh_of([q for q in quads if q.part == part], uv_of_cell), rgb_subdivisions)
        texture = _rgb_texture(semantic_atlas, objects, rng, stripes=part == "furniture")
        rgb_nodes.append((part, vertices, faces, uvs, texture, np.array([-0.4, 0.25, 0.1]) * (part_index + 1)))
        scene.rgb_faces += len(faces)
    scene.glb.write_bytes(_rgb_glb(rgb_nodes))
    scene.semantic_txt.write_bytes(_semantic_txt(objects, crlf).encode("utf-8"))
    return scene


def _house(rng: np.random.Generator) -> tuple[list[SynthObject], list[_Quad], int]:
    """Objects (with AABBs), the quads that carry them, and the cell that holds the rug too."""
    boxes = [  # category, region, min, max, part
        ("wall", 0, (-0.1, -0.1, 0.0), (7.1, 0.0, HOUSE_HEIGHT), "structure"),
        ("wall", 1, (-0.1, 4.0, 0.0), (7.1, 4.1, HOUSE_HEIGHT), "structure"),
        ("wall", 0, (-0.1, 0.0, 0.0), (0.0, 4.0, HOUSE_HEIGHT), "structure"),
        ("wall", 1, (7.0, 0.0, 0.0), (7.1, 4.0, HOUSE_HEIGHT), "structure"),
        ("wall", 0, (3.95, 0.0, 0.0), (4.05, 1.5, HOUSE_HEIGHT), "structure"),
        ("wall", 0, (3.95, 2.5, 0.0), (4.05, 4.0, HOUSE_HEIGHT), "structure"),
        ("table", 0, (2.8, 3.0, 0.0), (3.6, 3.7, 0.75), "furniture"),
        ("chair, office", 0, (0.3, 0.3, 0.0), (0.8, 0.8, 0.9), "furniture"),
        ("bed", 1, (5.0, 0.2, 0.0), (6.8, 2.2, 0.55), "furniture"),
        ("kitchen cabinet", 1, (4.2, 3.4, 0.0), (5.2, 3.9, 0.9), "furniture"),
        ("clutter", 1, (6.3, 3.3, 0.0), (6.8, 3.8, 0.4), "furniture"),  # colour not in the .txt
    ]
    colors = _distinct_colors(rng, len(boxes) + 4)
    objects: list[SynthObject] = []
    quads: list[_Quad] = []

    def add(category: str, region: int, lo, hi, color, **flags) -> int:
        objects.append(
            SynthObject(len(objects) + 1, category, region, color, np.array(lo, float), np.array(hi, float), **flags)
        )
        return len(objects) - 1

    floor0 = add("floor", 0, (0.0, 0.0, 0.0), (4.0, 4.0, 0.0), colors[0])
    quads.append(_Quad(_rectangle_z((0.0, 0.0), (4.0, 4.0), 0.0, up=True), floor0, "structure"))
    floor1 = add("floor", 1, (4.0, 0.0, 0.0), (7.0, 4.0, 0.0), colors[1])
    quads.append(_Quad(_rectangle_z((4.0, 0.0), (7.0, 4.0), 0.0, up=True), floor1, "structure"))
    rug_lo, rug_hi = [(4.0 * t / CELL_INNER) for t in RUG_TEXELS]
    # texel rows run top-down while y runs up the cell: rows [4, 12) cover y in [4 - 12/4, 4 - 4/4]
    add("rug", 0, (rug_lo, 4.0 - rug_hi, 0.0), (rug_hi, 4.0 - rug_lo, 0.0), colors[2])
    ceiling = add("ceiling", 0, (0.0, 0.0, HOUSE_HEIGHT), (7.0, 4.0, HOUSE_HEIGHT), (0, 0, 0), in_txt=False)
    quads.append(_Quad(_rectangle_z((0.0, 0.0), (7.0, 4.0), HOUSE_HEIGHT, up=False), ceiling, "structure"))
    for (category, region, lo, hi, part), color in zip(boxes, colors[3:]):
        if category == "kitchen cabinet":
            color = SHORT_HEX_COLOR
        index = add(category, region, lo, hi, color, in_txt=category != "clutter")
        quads.extend(_Quad(corners, index, part) for corners in _box_sides(np.array(lo), np.array(hi)))
    add("lamp", 1, (6.0, 3.0, 1.0), (6.2, 3.2, 1.4), colors[-1], has_surface=False)
    return objects, quads, floor0


def _distinct_colors(rng: np.random.Generator, count: int) -> list[tuple[int, int, int]]:
    """Unique colours above 0x101010 (so none is black or SHORT_HEX_COLOR)."""
    candidates = rng.integers(0x101010, 0xFFFFFF, size=4 * count)
    _, first = np.unique(candidates, return_index=True)
    keys = candidates[np.sort(first)][:count]
    return [((int(k) >> 16) & 255, (int(k) >> 8) & 255, int(k) & 255) for k in keys]


def _rectangle_z(lo, hi, z: float, *, up: bool) -> np.ndarray:
    """A horizontal rectangle; corner 0 at (x0, y0) and u along x, v along y for the up-facing one."""
    (x0, y0), (x1, y1) = lo, hi
    corners = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    return corners if up else corners[[0, 3, 2, 1]]


def _box_sides(lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """The five outward-facing sides of a box standing on the floor (no bottom)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    return [
        np.array([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]]),  # -y
        np.array([[x1, y1, z0], [x0, y1, z0], [x0, y1, z1], [x1, y1, z1]]),  # +y
        np.array([[x0, y1, z0], [x0, y0, z0], [x0, y0, z1], [x0, y1, z1]]),  # -x
        np.array([[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]]),  # +x
        np.array([[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]),  # +z
    ]


def _semantic_atlas(objects: list[SynthObject], rug_cell: int) -> tuple[np.ndarray, np.ndarray]:
    """One CELL x CELL block per object in its flat colour (black where unpainted); the rug sits inside the floor
    cell."""
    rows = -(-len(objects) // ATLAS_COLUMNS)
    atlas = np.zeros((rows * CELL, ATLAS_COLUMNS * CELL, 3), dtype=np.uint8)
    cell_origin = np.zeros((len(objects), 2), dtype=np.int64)  # (row, col) of each cell's top-left texel
    for index, obj in enumerate(objects):
        cell_origin[index] = (index // ATLAS_COLUMNS * CELL, index % ATLAS_COLUMNS * CELL)
        if obj.has_surface and obj.category != "rug":
            row, col = cell_origin[index]
            atlas[row : row + CELL, col : col + CELL] = obj.color
    rug = next(o for o in objects if o.category == "rug")
    row, col = cell_origin[rug_cell] + 1
    start, stop = RUG_TEXELS
    atlas[row + start : row + stop, col + start : col + stop] = rug.color
    return atlas, cell_origin


def _cell_uvs(cell_origin: np.ndarray, atlas_shape: tuple[int, ...]) -> np.ndarray:
    """(cells, 4, 2) trimesh-convention UVs (v up) of each cell's inner square, corner order of `_Quad`."""
    height, width = atlas_shape[:2]
    top, left = cell_origin[:, 0] + 1, cell_origin[:, 1] + 1
    u0, u1 = left / width, (left + CELL_INNER) / width
    v1, v0 = 1.0 - top / height, 1.0 - (top + CELL_INNER) / height
    return np.stack(
        [np.stack([u0, v0], -1), np.stack([u1, v0], -1), np.stack([u1, v1], -1), np.stack([u0, v1], -1)], axis=1
    )


def _mesh_of(quads: list[_Quad], uv_of_cell: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and UVs of quads (4 own vertices each, two counter-clockwise triangles)."""
    vertices = np.concatenate([q.corners for q in quads])
    uvs = np.concatenate([uv_of_cell[q.cell] for q in quads])
    base = 4 * np.arange(len(quads))[:, None]
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
    return vertices, faces, uvs


def _subdivided(
    mesh: tuple[np.ndarray, np.ndarray, np.ndarray], times: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from trimesh.remesh import subdivide

    vertices, faces, uvs = mesh
    for _ in range(times):
        vertices, faces, attributes = subdivide(vertices, faces, vertex_attributes={"uv": uvs})
        uvs = attributes["uv"]
    return vertices, faces, uvs


def _rgb_texture(
    semantic_atlas: np.ndarray, objects: list[SynthObject], rng: np.random.Generator, *, stripes: bool
) -> bytes:
    """A JPEG photo-like texture on the semantic layout: per-object paint, a checker (or stripe) pattern and noise."""
    from PIL import Image

    keys, inverse = np.unique(_packed(semantic_atlas.reshape(-1, 3)), return_inverse=True)
    paint_by_key = {_packed(np.array([o.color]))[0]: _paint_of(o.category) for o in objects if o.color != (0, 0, 0)}
    paint = np.array([paint_by_key.get(key, _paint_of("ceiling")) for key in keys], dtype=np.float64)
    scale = RGB_TEXELS_PER_SEMANTIC_TEXEL
    image = np.repeat(np.repeat(paint[inverse.reshape(semantic_atlas.shape[:2])], scale, axis=0), scale, axis=1)
    rows, cols = np.indices(image.shape[:2])
    pattern = (cols // 8) % 2 if stripes else ((rows // 8) + (cols // 8)) % 2
    image = image + 12.0 * (pattern[..., None] - 0.5) + rng.normal(0.0, 3.0, image.shape)
    buffer = io.BytesIO()
    Image.fromarray(np.clip(image, 0, 255).astype(np.uint8)).save(buffer, format="JPEG", quality=90)
    return buffer.getvalue()


def _packed(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.int64)
    return (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]


def _paint_of(category: str) -> tuple[int, int, int]:
    """The RGB look of each category (black ceiling in the semantic texture, white in the photo)."""
    return {
        "floor": (150, 110, 70),
        "rug": (170, 40, 40),
        "ceiling": (245, 245, 240),
        "wall": (210, 205, 190),
        "table": (100, 70, 40),
        "chair, office": (40, 40, 45),
        "bed": (60, 90, 160),
        "kitchen cabinet": (220, 220, 225),
        "clutter": (90, 160, 90),
        "lamp": (250, 230, 150),
    }[category]


def _semantic_txt(objects: list[SynthObject], crlf: bool) -> str:
    """Header, then ``id,HEX,"name",region``; the short-hex colour loses its leading zero, one line is empty."""
    lines = ["HM3D Semantic Annotations"]
    for obj in objects:
        if not obj.in_txt:
            continue
        key = int(_packed(np.array([obj.color]))[0])
        hex_text = f"{key:X}" if obj.color == SHORT_HEX_COLOR else f"{key:06X}"
        lines.append(f'{obj.instance_id},{hex_text},"{obj.category}",{obj.region}')
        if obj.category == "table":
            lines.append("")
    newline = "\r\n" if crlf else "\n"
    return newline.join(lines) + newline


def _node_transform(translation: np.ndarray) -> np.ndarray:
    """Node matrix mapping stored Y-up geometry back to the Z-up frame: p = R^T g + t."""
    matrix = np.eye(4)
    matrix[:3, :3] = ZUP_TO_YUP.T
    matrix[:3, 3] = translation
    return matrix


def _stored(vertices: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Z-up vertices as the Y-up geometry stored under `_node_transform` (its inverse applied)."""
    return (vertices - translation) @ ZUP_TO_YUP.T


def _textured_mesh(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray, image, translation: np.ndarray):
    import trimesh
    from trimesh.visual.material import PBRMaterial

    material = PBRMaterial(
        baseColorTexture=image, baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0, roughnessFactor=1.0
    )
    visual = trimesh.visual.TextureVisuals(uv=uvs, material=material)
    return trimesh.Trimesh(_stored(vertices, translation), faces, visual=visual, process=False)


def _semantic_glb(mesh: tuple[np.ndarray, np.ndarray, np.ndarray], atlas: np.ndarray, translation: np.ndarray) -> bytes:
    """The semantic mesh as habitat expects it: unlit material, NEAREST-sampled PNG colour texture."""
    import trimesh
    from PIL import Image

    vertices, faces, uvs = mesh
    scene = trimesh.Scene()
    scene.add_geometry(
        _textured_mesh(vertices, faces, uvs, Image.fromarray(atlas), translation),
        node_name="semantic",
        geom_name="semantic",
        transform=_node_transform(translation),
    )

    def unlit_nearest(gltf: dict) -> None:
        gltf["samplers"] = [
            {"magFilter": GL_NEAREST, "minFilter": GL_NEAREST, "wrapS": GL_CLAMP_TO_EDGE, "wrapT": GL_CLAMP_TO_EDGE}
        ]
        for texture in gltf["textures"]:
            texture["sampler"] = 0
        for material in gltf["materials"]:
            material["extensions"] = {"KHR_materials_unlit": {}}
        gltf["extensionsUsed"] = sorted(set(gltf.get("extensionsUsed", [])) | {"KHR_materials_unlit"})

    return patch_glb_json(scene.export(file_type="glb"), unlit_nearest)


def _rgb_glb(nodes: list) -> bytes:
    import trimesh
    from PIL import Image

    scene = trimesh.Scene()
    for name, vertices, faces, uvs, jpeg, translation in nodes:
        image = Image.open(io.BytesIO(jpeg))  # format "JPEG": trimesh embeds the bytes without re-encoding
        scene.add_geometry(
            _textured_mesh(vertices, faces, uvs, image, translation),
            node_name=name,
            geom_name=name,
            transform=_node_transform(translation),
        )
    return scene.export(file_type="glb")


def patch_glb_json(glb: bytes, edit) -> bytes:
    """Re-pack a glb after ``edit(gltf_json_dict)`` (trimesh cannot write unlit materials or samplers)."""
    json_length = struct.unpack("<I", glb[12:16])[0]
    gltf = json.loads(glb[20 : 20 + json_length])
    binary_chunk = glb[20 + json_length :]
    edit(gltf)
    text = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + binary_chunk
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _dataset_config() -> dict:
    """The scene-dataset config of the semantic-configs release, declaring the assets Z-up, front +Y."""
    return {
        "stages": {
            "default_attributes": {
                "up": [0, 0, 1],
                "front": [0, 1, 0],
                "origin": [0, 0, 0],
                "shader_type": "flat",
                "semantic_asset": "%%CONFIG_NAME_AS_ASSET_FILENAME%%.semantic.glb",
                "semantic_descriptor_filename": "%%CONFIG_NAME_AS_ASSET_FILENAME%%.semantic.txt",
                "has_semantic_textures": True,
            },
            "paths": {".json": ["*/*.stage_config.json"]},
        },
        "scene_instances": {"paths": {".json": ["*/*.basis.scene_instance.json"]}},
    }
