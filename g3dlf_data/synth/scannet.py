"""A synthetic ScanNet v2 release, byte-faithful to the real one (docs/dataset-formats.md §1), plus its
ScanRefer, Nr3D / Sr3D and SceneVerse annotations.

In: a seed and size options. Out (under ``out``):
```
scans/scene%04d_00/            train + val scenes: .sens, .txt, _vh_clean_2.ply, _vh_clean_2.labels.ply,
                               _vh_clean_2.0.010000.segs.json, .aggregation.json
scans_test/scene%04d_00/       test scenes (only with test_scenes > 0): .sens, .txt (no axisAlignment), _vh_clean_2.ply
scannetv2-labels.combined.tsv  17 columns, CRLF, empty cells as in the release
Tasks/Benchmark/scannetv2_{train,val,test}.txt   unsorted ids, LF, trailing newline
ScanRefer/, ReferIt3D/, SceneVerse/ScanNet/      see `g3dlf_data.synth.annotations`
```
and a `SynthRelease` with every path and the ground truth per scene. Each room is generated in the
aligned frame; the mesh and the .sens poses are stored in a raw frame ``raw = inv(A) @ aligned`` where
A (the txt's ``axisAlignment``) is a yaw by a non-trivial angle plus a translation.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from g3dlf_data.scan.labels import NYU40_PALETTE
from g3dlf_data.scan.scene import Intrinsics
from g3dlf_data.synth import annotations
from g3dlf_data.synth.room import Room, RoomRenderer, generate_room, scan_trajectory
from g3dlf_data.synth.scannet_truth import LABEL_ROWS, NYU40_OF_LABEL, TSV_COLUMNS, SynthObject, SynthScene
from g3dlf_data.synth.vla3d import write_vla3d


class Calibration(NamedTuple):
    """A typical ScanNet camera at its native size; `scannet_intrinsics` scales it to the asked size."""

    native_size: tuple[int, int]
    focal: float
    principal_point: tuple[float, float]


COLOR_CALIBRATION = Calibration((1296, 968), 1170.187988, (647.75, 483.75))
DEPTH_CALIBRATION = Calibration((640, 480), 571.623718, (319.5, 239.5))
SENSOR_NAME = b"StructureSensor"
DEPTH_SHIFT = 1000.0
COMPRESSION_JPEG, COMPRESSION_ZLIB_USHORT = 2, 1
FRAME_INTERVAL_US = 33_333  # 30 Hz
SEGMENT_PATCH_M = 0.3  # edge of the surface patches that stand in for the over-segmentation
# `real_size=True`: a room of ScanNet's size (~120k vertices, 64 instances, a 4-9 m floor plan; see
# `generate_room`) and frames with a photograph's grain, about 660 KB each (JPEG ~390 KB + zlib depth ~280 KB).
REAL_SIZE_ROOM = {"vertices": 120_000, "clutter": 20, "extent_scale": 1.45, "annotated_objects": 64}
REAL_SIZE_JPEG_QUALITY = 92
LIGHT_JPEG_QUALITY = 90


@dataclass(frozen=True)
class SensorNoise:
    """What makes a rendered view compress like a real frame: per-pixel colour noise (standard deviation in
    8-bit levels, before JPEG encoding) and depth noise growing with range (sigma = ``depth_per_m2`` * z^2)."""

    color_sigma: float = 5.0
    depth_per_m2: float = 0.0008

    def color(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        noise = rng.normal(0.0, self.color_sigma, rgb.shape).astype(np.float32)
        noise += rgb
        return np.clip(noise, 0, 255).astype(np.uint8)

    def depth(self, depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        noisy = depth_m + rng.normal(0.0, 1.0, depth_m.shape).astype(np.float32) * (
            self.depth_per_m2 * depth_m * depth_m
        )
        return np.where(depth_m > 0, noisy, 0.0)


SEGS_PARAMS = {
    "kThresh": "0.01",
    "segMinVerts": "20",
    "minPoints": "750",
    "maxPoints": "30000",
    "thinThresh": "0.05",
    "flatThresh": "0.001",
    "minLength": "0.02",
    "maxLength": "1",
}


@dataclass(frozen=True)
class SynthRelease:
    root: Path
    scans_dir: Path
    scans_test_dir: Path | None
    label_tsv: Path
    split_dir: Path
    scanrefer_file: Path
    sceneverse_root: Path  # <root>/SceneVerse/ScanNet
    referit3d_files: tuple[Path, Path]  # <root>/ReferIt3D/nr3d.csv, sr3d.csv
    scenes: list[SynthScene]
    vla3d_root: Path | None = None  # <root>/VLA-3D, when written


def scannet_intrinsics(size: tuple[int, int], calibration: Calibration, rng: np.random.Generator) -> Intrinsics:
    """ScanNet-like pinhole intrinsics for ``size`` (focal within ~1% of the typical value, as scenes vary)."""
    (native_w, native_h), (mx, my) = calibration.native_size, calibration.principal_point
    width, height = size
    focal = calibration.focal * rng.uniform(0.99, 1.01)
    return Intrinsics(
        width,
        height,
        focal * width / native_w,
        focal * height / native_h,
        mx * width / native_w,
        my * height / native_h,
    )


def _format_matrix(matrix: np.ndarray) -> str:
    return " ".join(f"{value:f}" for value in np.asarray(matrix).reshape(-1))


def random_axis_alignment(rng: np.random.Generator) -> np.ndarray:
    """A yaw by a clearly non-axis angle plus a translation, rounded as the txt's ``%f`` stores it."""
    yaw = rng.uniform(0.15, 1.4) + rng.integers(4) * np.pi / 2
    raw_center = np.array([*rng.uniform(1.5, 4.0, 2), rng.uniform(-0.1, 0.1)])
    alignment = np.eye(4)
    alignment[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    alignment[:3, 3] = -alignment[:3, :3] @ raw_center
    return np.array(_format_matrix(alignment).split(), dtype=np.float64).reshape(4, 4)


def segment_indices(room: Room, rng: np.random.Generator) -> np.ndarray:
    """segIndices: per vertex, the root vertex id of its segment (a ~0.3 m patch of one object's surface).

    As in the release the root is an arbitrary member of its segment, so values are sparse and not contiguous.
    """
    cells = np.floor(room.vertices / SEGMENT_PATCH_M).astype(np.int64)
    keys = np.column_stack([room.vertex_object, cells])
    _, segment = np.unique(keys, axis=0, return_inverse=True)
    segment = segment.reshape(-1)
    shuffled = rng.permutation(len(segment))
    _, first = np.unique(segment[shuffled], return_index=True)
    root_of_segment = shuffled[first]
    return root_of_segment[segment]


def write_ply(
    path: Path, vertices: np.ndarray, colors: np.ndarray, triangles: np.ndarray, labels: np.ndarray | None = None
) -> None:
    """Binary little-endian PLY as ScanNet ships it: _vh_clean_2.ply, or labels.ply when ``labels`` is given."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"comment {'VCGLIB' if labels is None else 'MLIB'} generated",
        f"element vertex {len(vertices)}",
    ]
    header += [
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property uchar alpha",
    ]
    if labels is not None:
        fields.append(("label", "<u2"))
        header.append("property ushort label")
    header += [f"element face {len(triangles)}", "property list uchar int vertex_indices", "end_header"]
    vertex_records = np.zeros(len(vertices), dtype=fields)
    for axis, name in enumerate("xyz"):
        vertex_records[name] = vertices[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertex_records[name] = colors[:, channel]
    vertex_records["alpha"] = 255
    if labels is not None:
        vertex_records["label"] = labels
    face_records = np.zeros(len(triangles), dtype=[("count", "u1"), ("vertex_indices", "<i4", (3,))])
    face_records["count"] = 3
    face_records["vertex_indices"] = triangles
    with open(path, "wb") as stream:
        stream.write(("\n".join(header) + "\n").encode("ascii"))
        stream.write(vertex_records.tobytes())
        stream.write(face_records.tobytes())


def _intrinsic_matrix(intrinsics: Intrinsics) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = intrinsics.matrix()
    return matrix


def _imu_records(count: int, duration_us: int, rng: np.random.Generator) -> bytes:
    """``count`` 128-byte IMU records: rotationRate, acceleration, magneticField, attitude, gravity (3 x f64 each),
    uint64 µs."""
    gravity = np.array([0.0, -0.99, -0.12]) + rng.normal(0, 0.01, (count, 3))
    values = np.concatenate(
        [
            rng.normal(0, 0.2, (count, 3)),
            gravity + rng.normal(0, 0.02, (count, 3)),
            rng.normal([22.0, -4.0, -38.0], 2.0, (count, 3)),
            rng.normal(0, 0.3, (count, 3)),
            gravity,
        ],
        axis=1,
    )
    records = np.zeros(count, dtype=[("values", "<f8", (15,)), ("timestamp", "<u8")])
    records["values"] = values
    records["timestamp"] = np.sort(rng.integers(0, max(duration_us, 1), count))
    return records.tobytes()


def _encode_view(
    renderer: RoomRenderer,
    color: Intrinsics,
    depth: Intrinsics,
    camera_to_world: np.ndarray,
    jpeg_quality: int,
    noise: SensorNoise | None,
    rng: np.random.Generator,
) -> tuple[bytes, bytes]:
    """A JPEG of the colour view and the zlib (level 4, header 78 5E) uint16-mm depth of the depth view,
    both with ``noise`` added first when given."""
    rgb = renderer.render(color, camera_to_world).rgb
    depth_m = renderer.render(depth, camera_to_world).depth
    if noise is not None:
        rgb, depth_m = noise.color(rgb, rng), noise.depth(depth_m, rng)
    ok, jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    depth_mm = np.clip(np.rint(depth_m * DEPTH_SHIFT), 0, 65535).astype("<u2")
    return jpeg.tobytes(), zlib.compress(depth_mm.tobytes(), 4)


def write_sens(
    path: Path,
    renderer: RoomRenderer,
    color: Intrinsics,
    depth: Intrinsics,
    raw_poses: np.ndarray,
    render_poses: np.ndarray,
    *,
    jpeg_quality: int,
    distinct_views: int,
    imu_records: int,
    noise: SensorNoise | None,
    rng: np.random.Generator,
) -> None:
    """Stream a version-4 .sens: header, one record per pose, then the IMU section.

    ``raw_poses`` are what the file stores (-inf rows for lost tracking); ``render_poses`` the aligned
    poses the images are rendered from. Only the first ``distinct_views`` views are rendered; later
    frames reuse their payloads in turn (with their own pose and timestamps). ``noise``: see `SensorNoise`.
    """
    start_us = int(rng.integers(10**12, 2 * 10**12))
    with open(path, "wb") as stream:
        stream.write(struct.pack("<IQ", 4, len(SENSOR_NAME)) + SENSOR_NAME)
        for matrix in (_intrinsic_matrix(color), np.eye(4), _intrinsic_matrix(depth), np.eye(4)):
            stream.write(matrix.astype("<f4").tobytes())
        stream.write(
            struct.pack(
                "<iiIIIIfQ",
                COMPRESSION_JPEG,
                COMPRESSION_ZLIB_USHORT,
                color.width,
                color.height,
                depth.width,
                depth.height,
                DEPTH_SHIFT,
                len(raw_poses),
            )
        )
        payloads: list[tuple[bytes, bytes]] = []
        for index, raw_pose in enumerate(raw_poses):
            if index < distinct_views:
                payloads.append(_encode_view(renderer, color, depth, render_poses[index], jpeg_quality, noise, rng))
            jpeg, depth_stream = payloads[index % distinct_views]
            timestamp = start_us + index * FRAME_INTERVAL_US
            stream.write(raw_pose.astype("<f4").tobytes())
            stream.write(struct.pack("<QQQQ", timestamp, timestamp + 210, len(jpeg), len(depth_stream)))
            stream.write(jpeg)
            stream.write(depth_stream)
        stream.write(struct.pack("<Q", imu_records))
        stream.write(_imu_records(imu_records, len(raw_poses) * FRAME_INTERVAL_US, rng))


def write_scene_info(path: Path, scene: SynthScene, *, imu_records: int, with_color_to_depth: bool) -> None:
    """sceneXXXX_YY.txt: ``key = value`` lines in alphabetical key order; test scenes have no axisAlignment."""
    color, depth, num_frames = scene.color_intrinsics, scene.depth_intrinsics, len(scene.aligned_poses)
    info = {
        "colorHeight": color.height,
        "colorWidth": color.width,
        "depthHeight": depth.height,
        "depthWidth": depth.width,
        "fx_color": f"{color.fx:f}",
        "fx_depth": f"{depth.fx:f}",
        "fy_color": f"{color.fy:f}",
        "fy_depth": f"{depth.fy:f}",
        "mx_color": f"{color.cx:f}",
        "mx_depth": f"{depth.cx:f}",
        "my_color": f"{color.cy:f}",
        "my_depth": f"{depth.cy:f}",
        "numColorFrames": num_frames,
        "numDepthFrames": num_frames,
        "numIMUmeasurements": imu_records,
        "sceneType": scene.room.scene_type,
    }
    if scene.split != "test":
        info["axisAlignment"] = _format_matrix(scene.axis_alignment)
    if with_color_to_depth:
        info["colorToDepthExtrinsics"] = _format_matrix(np.eye(4))
    path.write_text("".join(f"{key} = {info[key]}\n" for key in sorted(info)))


def write_annotation_files(scene: SynthScene, rng: np.random.Generator) -> None:
    """labels.ply, segs.json and aggregation.json of a train/val scene."""
    sid, room = scene.scene_id, scene.room
    labels = scene.vertex_nyu40()
    write_ply(
        scene.scene_dir / f"{sid}_vh_clean_2.labels.ply",
        scene.raw_vertices(),
        NYU40_PALETTE[labels],
        room.triangles,
        labels,
    )
    seg_indices = segment_indices(room, rng)
    segs_name = f"{sid}_vh_clean_2.0.010000.segs.json"
    (scene.scene_dir / segs_name).write_text(
        json.dumps({"params": SEGS_PARAMS, "sceneId": f"{sid}_vh_clean_2", "segIndices": seg_indices.tolist()})
    )
    groups = [
        {
            "id": obj.object_id,
            "objectId": obj.object_id,
            "segments": np.unique(seg_indices[room.vertex_object == obj.object_id]).tolist(),
            "label": obj.label,
        }
        for obj in scene.objects
    ]
    aggregation = {
        "sceneId": f"scannet.{sid}",
        "appId": "Aggregator.v2",
        "segGroups": groups,
        "segmentsFile": f"scannet.{segs_name}",
    }
    (scene.scene_dir / f"{sid}.aggregation.json").write_text(json.dumps(aggregation))


def write_scene(
    scans_dir: Path,
    scene_id: str,
    split: str,
    rng: np.random.Generator,
    *,
    frames: int,
    color_size: tuple[int, int],
    depth_size: tuple[int, int],
    jpeg_quality: int,
    invalid_pose_frames: tuple[int, ...],
    distinct_views: int,
    imu_records: int,
    with_color_to_depth: bool,
    real_size: bool = False,
) -> SynthScene:
    """Generate one room and write its scan folder; test scenes get only .sens, .txt and _vh_clean_2.ply.
    ``real_size``: a ScanNet-sized room and noisy frames (`REAL_SIZE_ROOM`, `SensorNoise`)."""
    room = generate_room(rng, **REAL_SIZE_ROOM) if real_size else generate_room(rng)
    alignment = random_axis_alignment(rng)
    aligned_poses = scan_trajectory(room, frames, rng)
    scene_dir = scans_dir / scene_id
    scene_dir.mkdir(parents=True, exist_ok=True)
    scene = SynthScene(
        scene_id=scene_id,
        split=split,
        scene_dir=scene_dir,
        room=room,
        axis_alignment=alignment,
        objects=[
            SynthObject(i, obj.label, NYU40_OF_LABEL[obj.label], room.object_aabb(i))
            for i, obj in enumerate(room.objects)
            if obj.annotated
        ],
        aligned_poses=aligned_poses,
        invalid_pose_frames=invalid_pose_frames,
        color_intrinsics=scannet_intrinsics(color_size, COLOR_CALIBRATION, rng),
        depth_intrinsics=scannet_intrinsics(depth_size, DEPTH_CALIBRATION, rng),
    )
    raw_poses = np.linalg.inv(alignment) @ aligned_poses
    raw_poses[list(invalid_pose_frames)] = -np.inf
    write_sens(
        scene_dir / f"{scene_id}.sens",
        RoomRenderer(room),
        scene.color_intrinsics,
        scene.depth_intrinsics,
        raw_poses,
        aligned_poses,
        jpeg_quality=jpeg_quality,
        distinct_views=distinct_views,
        imu_records=imu_records,
        noise=SensorNoise() if real_size else None,
        rng=rng,
    )
    write_scene_info(
        scene_dir / f"{scene_id}.txt", scene, imu_records=imu_records, with_color_to_depth=with_color_to_depth
    )
    write_ply(scene_dir / f"{scene_id}_vh_clean_2.ply", scene.raw_vertices(), room.colors, room.triangles)
    if split != "test":
        write_annotation_files(scene, rng)
    return scene


def write_label_tsv(path: Path) -> None:
    """scannetv2-labels.combined.tsv: header + rows, tab-separated, CRLF like the copies ScanRefer ships."""
    path.write_bytes("".join("\t".join(row) + "\r\n" for row in (TSV_COLUMNS, *LABEL_ROWS)).encode("utf-8"))


def write_split_files(split_dir: Path, scenes: Sequence[SynthScene], rng: np.random.Generator) -> None:
    """Tasks/Benchmark/scannetv2_<split>.txt: one id + LF per line, in a shuffled (not sorted) order."""
    split_dir.mkdir(parents=True, exist_ok=True)
    for split in ("train", "val", "test"):
        ids = [scene.scene_id for scene in scenes if scene.split == split]
        ids = [ids[i] for i in rng.permutation(len(ids))]
        if len(ids) > 1 and ids == sorted(ids):
            ids = ids[1:] + ids[:1]
        (split_dir / f"scannetv2_{split}.txt").write_bytes("".join(f"{scene_id}\n" for scene_id in ids).encode("ascii"))


def write_scannet_release(
    out: Path,
    *,
    scenes: int = 2,
    frames: int = 40,
    color_size: tuple[int, int] | None = None,
    depth_size: tuple[int, int] | None = None,
    seed: int = 0,
    val_scenes: int | None = None,
    test_scenes: int = 0,
    jpeg_quality: int | None = None,
    invalid_pose_frames: Sequence[int] | None = None,
    distinct_views: int | None = None,
    imu_records: int = 4,
    real_size: bool = False,
    vla3d_statements: int | None = None,
) -> SynthRelease:
    """Write a synthetic ScanNet v2 release with ScanRefer, Nr3D / Sr3D and SceneVerse annotations under ``out``
    (and, when ``vla3d_statements`` is given, a VLA-3D release with up to that many statements a scene under
    ``out/VLA-3D``, `g3dlf_data.synth.vla3d`).

    ``scenes`` train+val scenes (the last ``val_scenes`` are val; default a fifth, at least one when
    scenes > 1) and ``test_scenes`` more under scans_test/. Sizes are (width, height). Every scene stores
    -inf poses at ``invalid_pose_frames`` (default: frame ``frames // 3``). ``distinct_views`` renders
    only that many views and cycles their payloads (fast benchmark data; images then stop matching poses).
    Scenes with an odd index omit colorToDepthExtrinsics from their txt, as some real scenes do.

    Light by default (small rooms, clean 640x480 colour at JPEG quality 90, 320x240 depth); ``real_size``
    writes what real scans weigh: ScanNet-sized meshes (`REAL_SIZE_ROOM`) and frames of about 660 KB
    (`SensorNoise`, quality 92, the sensor's 1296x968 / 640x480 unless sizes are given).
    """
    out = Path(out)
    color_size = color_size or (COLOR_CALIBRATION.native_size if real_size else (640, 480))
    depth_size = depth_size or (DEPTH_CALIBRATION.native_size if real_size else (320, 240))
    jpeg_quality = jpeg_quality or (REAL_SIZE_JPEG_QUALITY if real_size else LIGHT_JPEG_QUALITY)
    invalid = tuple(sorted(set(invalid_pose_frames if invalid_pose_frames is not None else (frames // 3,))))
    val = val_scenes if val_scenes is not None else (max(1, round(scenes / 5)) if scenes > 1 else 0)
    views = frames if distinct_views is None else min(distinct_views, frames)
    if (
        scenes < 1
        or frames < 1
        or not 0 <= val <= scenes
        or test_scenes < 0
        or views < 1
        or any(not 0 <= i < frames for i in invalid)
    ):
        raise ValueError(
            "need scenes >= 1, frames >= 1, 0 <= val_scenes <= scenes, test_scenes >= 0, distinct_views >= 1 and "
            f"invalid_pose_frames within [0, {frames}); got scenes={scenes}, frames={frames}, val_scenes={val}, "
            f"test_scenes={test_scenes}, distinct_views={distinct_views}, invalid_pose_frames={invalid}"
        )
    splits = ["train"] * (scenes - val) + ["val"] * val + ["test"] * test_scenes
    written = []
    for index, split in enumerate(splits):
        rng = np.random.default_rng([seed, index])
        scans_dir = out / ("scans_test" if split == "test" else "scans")
        written.append(
            write_scene(
                scans_dir,
                f"scene{index:04d}_00",
                split,
                rng,
                frames=frames,
                color_size=color_size,
                depth_size=depth_size,
                jpeg_quality=jpeg_quality,
                invalid_pose_frames=invalid,
                distinct_views=views,
                imu_records=imu_records,
                with_color_to_depth=index % 2 == 0,
                real_size=real_size,
            )
        )
    label_tsv = out / "scannetv2-labels.combined.tsv"
    write_label_tsv(label_tsv)
    split_dir = out / "Tasks" / "Benchmark"
    write_split_files(split_dir, written, np.random.default_rng([seed, len(splits)]))
    annotated = [scene for scene in written if scene.split != "test"]
    return SynthRelease(
        root=out,
        scans_dir=out / "scans",
        scans_test_dir=out / "scans_test" if test_scenes else None,
        label_tsv=label_tsv,
        split_dir=split_dir,
        scanrefer_file=annotations.write_scanrefer(out / "ScanRefer", annotated),
        sceneverse_root=annotations.write_sceneverse_scannet(out / "SceneVerse" / "ScanNet", annotated),
        referit3d_files=annotations.write_referit3d(out / "ReferIt3D", annotated),
        scenes=written,
        vla3d_root=None
        if vla3d_statements is None
        else write_vla3d(out / "VLA-3D", scannet=annotated, statements=vla3d_statements),
    )
