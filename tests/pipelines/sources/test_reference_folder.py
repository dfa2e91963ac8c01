"""`ingest reference`: the reference trainer's data/ folder, from export-reference and as the authors write it.

Round trip: a synthetic ScanNet release (native formats) -> `ingest scannet` -> `export-reference` -> `ingest
reference`, compared scene for scene with the first dataset. Authors' layout: the same export rewritten the way
the g3D-LF authors' scripts leave it (every 20th frame, opaque 3dff tags, no export record) with the defects real
folders have, each of which must come back as a report entry or a one-line error naming the file.
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.dataset.report import SceneReport
from g3dlf_data.errors import InputError
from g3dlf_data.scan.imaging import decode_depth
from g3dlf_data.scan.safe_load import load_pth
from g3dlf_data.synth.scannet import write_scannet_release
from pipelines import reference_export as er
from pipelines.ingest_driver import LanguageInputs, dry_run, ingest
from pipelines.sources import reference
from tests.conftest import joined_by_scene

EVERY = 2
SIZE = (32, 24)
POINT_COLUMNS = ("x", "y", "z", "red", "green", "blue", "instance_id", "nyu40_id")
INSTANCE_COLUMNS = ("instance_id", "raw_category", "category", "nyu40_id", "nyu40_class", "scannet_label_id")
AABB = ("point_count", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax", "cx", "cy", "cz")


def _language(release) -> LanguageInputs:
    return LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent, tuple(release.referit3d_files))


@pytest.fixture(scope="module")
def round_trip(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reference")
    release = write_scannet_release(tmp / "raw", scenes=2, frames=12, color_size=(96, 72), depth_size=(64, 48))
    ingest("scannet", release.root, tmp / "ds", language=_language(release), progress=False)
    exported = er.export_reference(tmp / "ds", tmp / "data", every=EVERY, size=SIZE, progress=False)
    options = reference.Options(labels_tsv=str(release.label_tsv), split_dir=str(release.split_dir))
    bare = ingest("reference", tmp / "data", tmp / "ref", options, progress=False)
    joined = ingest("reference", tmp / "data", tmp / "ref_lang", options, language=_language(release), progress=False)
    return release, tmp, exported, bare, joined


def test_round_trip_points_and_instances_are_exact(round_trip):
    _, tmp, _, bare, _ = round_trip
    ours, back = DatasetReader(tmp / "ds"), DatasetReader(tmp / "ref")
    assert back.scene_ids() == ours.scene_ids() == ["scene0000_00", "scene0001_00"]
    assert sorted(bare.scenes_written) == ours.scene_ids() and not bare.scenes_failed
    for scene_id in ours.scene_ids():
        before, after = ours.points(scene_id, POINT_COLUMNS), back.points(scene_id, POINT_COLUMNS)
        assert len(after["x"]) == len(before["x"]) > 1000
        for column in POINT_COLUMNS:  # vertex order, bit for bit
            np.testing.assert_array_equal(after[column], before[column], err_msg=column)
        instances_before = _by_instance(ours.instances(scene_id))
        instances_after = _by_instance(back.instances(scene_id))
        assert len(instances_after) == len(instances_before) > 3
        for a, b in zip(instances_before, instances_after):
            assert {c: b[c] for c in INSTANCE_COLUMNS} == {c: a[c] for c in INSTANCE_COLUMNS}
            assert {c: b[c] for c in AABB} == {c: a[c] for c in AABB}
        scene_before, scene_after = ours.scene(scene_id), back.scene(scene_id)
        assert scene_after["source"] == "scannet" and scene_after["metadata"]["ingested_from"] == "reference"
        assert scene_after["split"] == scene_before["split"] != ""
        assert {
            er.ALIGN_FILE,
            f"{er.POINTS_DIR}/{scene_id}.pth",
            f"{er.FRAMES_DIR}/{scene_id}/color/*.jpg (5 read)",
        } <= set(scene_after["raw_files"])
        np.testing.assert_array_equal(scene_after["raw_to_world"], scene_before["raw_to_world"])
        assert not np.allclose(scene_after["raw_to_world"], np.eye(4))  # the align matrix is really applied


def test_round_trip_frames_poses_intrinsics_and_bytes(round_trip):
    release, tmp, _, _, _ = round_trip
    ours, back = DatasetReader(tmp / "ds"), DatasetReader(tmp / "ref")
    for truth in release.scenes:
        scene_id = truth.scene_id
        before, after = ours.frames(scene_id), back.frames(scene_id)
        written = [k for k in range(0, 12, EVERY) if k not in truth.invalid_pose_frames]
        assert after.frame_index.tolist() == written and after.pose_valid.all()
        folder = tmp / "data" / er.FRAMES_DIR / scene_id
        payloads = back.read_frames(scene_id, written, ("color", "depth"))
        for k in written:
            row, original = after.row(k), before.row(k)
            pose_error = np.abs(after.camera_to_world[row] - before.camera_to_world[original])
            assert pose_error[:3, 3].max() <= 1e-6 and pose_error.max() <= 2e-6  # the %f text precision
            expected = er.export_intrinsics(before.intrinsics(original, "depth"), *SIZE)
            for which in ("depth", "color"):
                got = after.intrinsics(row, which)
                assert (got.width, got.height) == SIZE
                np.testing.assert_allclose(got.matrix(), expected.matrix(), rtol=0, atol=1e-6)
            assert payloads[k]["color"] == (folder / "color" / f"{k}.jpg").read_bytes()  # verbatim
            assert payloads[k]["depth"] == (folder / "depth" / f"{k}.png").read_bytes()
            depth = decode_depth(payloads[k]["depth"], "png_u16", *SIZE)
            np.testing.assert_array_equal(depth, cv2.imread(str(folder / "depth" / f"{k}.png"), cv2.IMREAD_UNCHANGED))
        meta = after.table.select(["depth_encoding", "depth_scale", "color_encoding"]).to_pylist()
        assert {tuple(m.values()) for m in meta} == {("png_u16", 1000.0, "jpeg")}


def _content(d: dict) -> tuple:
    return d["instance_id"], d["granularity"], d["source"], d["text"]


def _by_id(descriptions: list[dict]) -> list[dict]:
    return sorted(descriptions, key=lambda d: d["description_id"])


def _by_instance(instances: list[dict]) -> list[dict]:
    return sorted(instances, key=lambda i: i["instance_id"])


def test_round_trip_descriptions_without_the_annotation_files(round_trip):
    _, tmp, exported, bare, _ = round_trip
    ours, back = DatasetReader(tmp / "ds"), DatasetReader(tmp / "ref")
    for scene_id in ours.scene_ids():
        before = ours.descriptions(scene_id)
        captions = [d for d in before if d["granularity"] == "scene_caption"]
        after = back.descriptions(scene_id)
        assert captions and all(d["instance_id"] is not None for d in after)
        assert sorted(map(_content, after)) == sorted(_content(d) for d in before if d["instance_id"] is not None)
        export = next(s for s in exported.scenes if s.scene_id == scene_id)
        [left_out] = [e for e in export.entries if e.reason == "scene_level"]  # the export reports the captions
        assert left_out.action == "skipped" and left_out.count == len(captions)
        [note] = [e for e in bare.entries if e.scene_id == scene_id and e.reason == "reference_annotations"]
        assert note.count == len(after) and "no anchors" in note.detail
    assert {e.reason for e in bare.entries if e.action == "skipped"} == set()  # nothing else was dropped


def test_round_trip_with_the_annotation_files_joins_each_description_once(round_trip):
    _, tmp, _, _, joined = round_trip
    ours, back = DatasetReader(tmp / "ds"), DatasetReader(tmp / "ref_lang")
    for scene_id in ours.scene_ids():
        before, after = ours.descriptions(scene_id), back.descriptions(scene_id)
        assert _by_id(after) == _by_id(before)  # ids, anchors, categories, captions: all of them
        assert any(d["anchor_instance_ids"] for d in after)
        [once] = [e for e in joined.entries if e.scene_id == scene_id and e.reason == "joined_once"]
        assert once.count == sum(d["instance_id"] is not None for d in before)  # every 3dff entry had its record


def test_a_rerun_resumes_every_complete_scene(round_trip):
    release, tmp, _, bare, _ = round_trip
    options = reference.Options(labels_tsv=str(release.label_tsv), split_dir=str(release.split_dir))
    again = ingest("reference", tmp / "data", tmp / "ref", options, progress=False)
    assert sorted(again.scenes_resumed) == sorted(bare.scenes_written) and not again.scenes_written
    assert again.totals() == bare.totals()


@pytest.fixture(scope="module")
def authors_folder(tmp_path_factory):
    """An export at every 20th frame, rewritten as the authors' scripts leave it, with real-world defects."""
    tmp = tmp_path_factory.mktemp("authors")
    release = write_scannet_release(
        tmp / "raw", scenes=3, frames=61, color_size=(96, 72), depth_size=(64, 48), invalid_pose_frames=[7]
    )
    ingest("scannet", release.root, tmp / "ds", language=_language(release), progress=False)
    data = tmp / "data"
    er.export_reference(tmp / "ds", data, every=20, size=SIZE, progress=False)
    (data / er.RECORD_FILE).unlink()
    a, b, c = (s.scene_id for s in release.scenes)
    frames = data / er.FRAMES_DIR
    (frames / a / "pose" / "40.txt").unlink()  # a missing pose file
    (frames / a / "pose" / "20.txt").write_text("-inf -inf -inf -inf\n" * 4)  # ScanNet's lost-tracking pose
    (frames / a / "depth" / "60.png").write_bytes((frames / a / "depth" / "60.png").read_bytes()[:100])
    (frames / a / "color" / "Thumbs.db").write_bytes(b"\0")
    points = data / er.POINTS_DIR
    xyz, rgb, label, instance = load_pth(points / f"{b}.pth")
    other = load_pth(points / f"{c}.pth")[3]
    torch.save((xyz, rgb, label, other), points / f"{b}.pth")  # the instance array of another scene
    (points / f"{c}.pth").rename(points / f"{c}_vh_clean_2.pth")  # the reference matches name[:12]
    annotations = data / er.ANNOTATION_FILES["scannet"]
    content = json.loads(annotations.read_text())
    for scene in content.values():  # the authors' tags are not <granularity>/<source>
        for entries in scene.values():
            for k, entry in enumerate(entries):
                entry[0] = f"item_{k}"
    content[a]["999"] = [["item_0", "the lamp nobody annotated"]]  # names an unknown instance
    content[a]["chair"] = [["item_0", "a key that is no instance id"]]
    annotations.write_text(json.dumps(content))
    return release, data, (a, b, c)


def test_authors_layout_defects_are_report_entries_or_one_line_errors(authors_folder, tmp_path):
    release, data, (a, b, c) = authors_folder
    report = ingest(
        "reference", data, tmp_path / "ds", reference.Options(labels_tsv=str(release.label_tsv)), progress=False
    )
    assert sorted(report.scenes_written) == [a, c]
    message = report.scenes_failed[b]
    assert message.startswith(str(data / er.POINTS_DIR / f"{b}.pth") + ": point arrays disagree in length")
    assert "\n" not in message
    entries = {(e.scene_id, e.action, e.reason): e for e in report.entries}
    missing = entries[(a, "skipped", "missing_file")]
    assert missing.count == 1 and "k=40: no 40.txt in pose/" in missing.detail
    corrupt = entries[(a, "skipped", "corrupt_depth")]
    assert corrupt.count == 1 and "60.png: truncated PNG" in corrupt.detail
    assert entries[(a, "flagged", "invalid_pose")].detail.startswith("k = 20 ")
    assert entries[(a, "flagged", "unread_file")].file.endswith("color/Thumbs.db")
    unknown = entries[(a, "skipped", "unknown_object")]
    assert unknown.count == 1 and unknown.file == "3dff/item_0"
    malformed = entries[(a, "skipped", "malformed_record")]
    assert (
        malformed.count == 1
        and "chair" in malformed.detail
        and malformed.file.endswith("3dff_scannet_annotations.json")
    )
    assert entries[(a, "flagged", "opaque_tag")].count > 0
    frames = DatasetReader(tmp_path / "ds").frames(a)
    assert frames.frame_index.tolist() == [0, 20] and frames.pose_valid.tolist() == [True, False]
    assert DatasetReader(tmp_path / "ds").frames(c).frame_index.tolist() == [0, 20, 40, 60]


def test_authors_layout_dry_run_lists_what_is_missing(authors_folder):
    _, data, (a, _, c) = authors_folder
    [plan] = dry_run("reference", data, reference.Options(), scenes=[a])
    sizes = dict(plan.files)
    assert sizes[f"{er.FRAMES_DIR}/{a}/pose/40.txt"] == -1
    assert sizes[f"{er.FRAMES_DIR}/{a}/pose/0.txt"] > 0 and sizes[er.ALIGN_FILE] > 0
    [plan] = dry_run("reference", data, reference.Options(), scenes=[c])
    assert f"{er.POINTS_DIR}/{c}_vh_clean_2.pth" in dict(plan.files)


def test_without_a_label_tsv_instances_keep_the_raw_category(round_trip, tmp_path):
    _, tmp, _, _, _ = round_trip
    report = SceneReport("scene0000_00")
    scene = reference.read_scene(tmp / "data", "scene0000_00", reference.Options(), report)
    ours = {i["instance_id"]: i for i in DatasetReader(tmp / "ds").instances("scene0000_00")}
    assert [i.instance_id for i in scene.instances] == sorted(ours)
    for instance in scene.instances:
        assert instance.category == instance.raw_category == ours[instance.instance_id]["raw_category"]
        assert instance.nyu40_id == ours[instance.instance_id]["nyu40_id"]  # the points' majority label
    [flag] = [e for e in report.entries if e.reason == "raw_category_only"]
    assert flag.action == "flagged" and flag.count == len(scene.instances)


def test_a_gap_in_the_frames_is_flagged(round_trip, tmp_path):
    _, tmp, _, _, _ = round_trip
    report = SceneReport("scene0000_00")
    scene = reference.read_scene(tmp / "data", "scene0000_00", reference.Options(), report)
    assert [f.frame_index for f in scene.frames()] == [0, 2, 6, 8, 10]  # frame 4 lost tracking: not exported
    [gap] = [e for e in report.entries if e.reason == "frame_gap"]
    assert gap.count == 1 and "k = 4 " in gap.detail and "only k < 4" in gap.detail


@pytest.mark.parametrize(
    ("path", "content", "problem"),
    [
        (er.ALIGN_FILE, b"{", "not valid JSON"),
        (er.ALIGN_FILE, b"{}", "has no matrix for scene0000_00"),
        (f"{er.FRAMES_DIR}/scene0000_00/intrinsic_depth.txt", b"1 0 0\n", "intrinsic_depth.txt must be 16 numbers"),
        (f"{er.LABELS_DIR}/scene0000_00.pth", b"not a zip", "not a torch.save zip container"),
    ],
)
def test_bad_scene_files_are_one_line_errors_naming_them(round_trip, tmp_path, path, content, problem):
    _, tmp, _, _, _ = round_trip
    data = tmp_path / "data"
    shutil.copytree(tmp / "data", data)
    (data / path).write_bytes(content)
    with pytest.raises(InputError) as caught:
        reference.read_scene(data, "scene0000_00", reference.Options(), SceneReport("scene0000_00"))
    assert caught.value.path == str(data / path) and problem in caught.value.problem


def test_split_from_the_lists_else_the_reference_train_list(round_trip, tmp_path):
    release, tmp, _, _, _ = round_trip
    data = tmp / "data"
    assert reference.scene_split(data, "scene0001_00", reference.Options(split_dir=str(release.split_dir))) == "val"
    assert reference.scene_split(data, "scene0000_00", reference.Options()) == ""  # nothing names it
    folder = tmp_path / "data"
    (folder / "ScanNet").mkdir(parents=True)
    (folder / reference.TRAIN_LIST).write_text('["scene0000_00", "scene0002_00"]')
    assert reference.scene_split(folder, "scene0000_00", reference.Options()) == "train"
    assert reference.scene_split(folder, "scene0001_00", reference.Options()) == ""
    (folder / reference.TRAIN_LIST).write_text('{"scene0000_00": 1}')
    with pytest.raises(InputError, match="expected a JSON list of scene ids"):
        reference.scene_split(folder, "scene0000_00", reference.Options())


def test_a_folder_without_the_layout_is_refused(tmp_path):
    with pytest.raises(InputError, match="holds neither ScanNet/scannet_train_images/frames_square/"):
        reference.discover_scenes(tmp_path, reference.Options())


def test_ingest_from_object_storage_matches_the_local_ingest(round_trip, s3_server, s3_bucket):
    from tests.s3_fixtures import upload_tree

    _, tmp, _, _, _ = round_trip
    uri = upload_tree(s3_server, tmp / "data", f"{s3_bucket}/data")
    options = reference.Options(labels_tsv=str(round_trip[0].label_tsv))
    report = ingest("reference", uri, f"{s3_bucket}/ds", options, scenes=["scene0000_00"], progress=False)
    assert report.scenes_written == ["scene0000_00"] and not report.scenes_failed
    local, remote = DatasetReader(tmp / "ref"), DatasetReader(f"{s3_bucket}/ds")
    for column in POINT_COLUMNS:
        np.testing.assert_array_equal(
            remote.points("scene0000_00", POINT_COLUMNS)[column], local.points("scene0000_00", POINT_COLUMNS)[column]
        )
    ks = local.frames("scene0000_00").frame_index.tolist()
    assert remote.read_frames("scene0000_00", ks, ("color", "depth")) == local.read_frames(
        "scene0000_00", ks, ("color", "depth")
    )
    np.testing.assert_array_equal(
        remote.frames("scene0000_00").camera_to_world, local.frames("scene0000_00").camera_to_world
    )


def test_hm3d_semantic_pth_maps_sceneverse_ids_as_the_crosswalk_does(tmp_path):
    from g3dlf_data.scan.scene import Description
    from g3dlf_data.synth.hm3d import write_hm3d
    from pipelines.sources import hm3d

    synth = write_hm3d(tmp_path / "hm3d", scenes=1, seed=1)
    truth = synth.scenes[0]
    chair, bed = truth.object("chair, office"), truth.object("bed")
    # the reference's file: (xyz, instance_id_to_object_type indexed by HM3D id -> [sceneverse id, category], ...)
    table = [[-1, "unannotated"]] * (1 + max(chair.instance_id, bed.instance_id))  # -1: no SceneVerse object
    table[chair.instance_id], table[bed.instance_id] = [5, "chair"], [6, "bed"]
    semantic_pth = truth.semantic_txt.with_name(truth.semantic_txt.name.replace(".txt", ".pth"))
    torch.save((np.zeros((3, 3)), table, np.zeros(3, np.int64)), semantic_pth)
    texts = [
        Description("d5", "the office chair", "referral", "sceneverse/anno", 5, [6]),
        Description("d9", "a ghost", "referral", "sceneverse/anno", 9),
    ]
    report = SceneReport("sceneverse-hm3d")
    joined = joined_by_scene(hm3d.sceneverse_join({truth.scene_id: texts}, synth.root, hm3d.Options(), report))
    [d5] = joined[truth.scene_id]
    assert (d5.instance_id, d5.anchor_instance_ids, d5.target_category) == (
        chair.instance_id,
        [bed.instance_id],
        "chair",
    )
    [skip] = report.entries
    assert (skip.reason, skip.count, skip.file) == ("no_crosswalk", 1, str(semantic_pth))
    torch.save((np.zeros((3, 3)), {1: "chair"}, np.zeros(3)), semantic_pth)
    with pytest.raises(InputError, match=r"element \[1\]\[1\] is 'chair'") as caught:
        joined_by_scene(hm3d.sceneverse_join({truth.scene_id: texts}, synth.root, hm3d.Options(), SceneReport("")))
    assert caught.value.path == str(semantic_pth)


def test_hm3d_3dff_annotations_map_through_the_crosswalk_and_join_sceneverse_once(tmp_path):
    from typer.testing import CliRunner

    from cli.data import app
    from g3dlf_data.synth.hm3d import write_hm3d

    synth = write_hm3d(tmp_path / "hm3d", scenes=1, seed=1)
    truth = synth.scenes[0]
    house = truth.scene_id.split("-", 1)[1]
    chair, bed = truth.object("chair, office"), truth.object("bed")
    table = [[-1, "unannotated"]] * (1 + max(chair.instance_id, bed.instance_id))
    table[chair.instance_id], table[bed.instance_id] = [5, "chair"], [6, "bed"]
    semantic_pth = truth.semantic_txt.with_name(truth.semantic_txt.name.replace(".txt", ".pth"))
    torch.save((np.zeros((3, 3)), table, np.zeros(3, np.int64)), semantic_pth)
    # the reference's file, keyed by the bare HM3D id (its dirname[6:17]) and SceneVerse object ids
    three_dff = tmp_path / "SceneVerse" / "HM3D" / "annotations" / "3dff_hm3d_annotations.json"
    three_dff.parent.mkdir(parents=True)
    entries = {
        "5": [["referral/sceneverse", "the office chair by the bed"], ["obj", "a black office chair"]],
        "6": [["referral/sceneverse", "the bed"], ["broken"]],
        "9": [["referral/sceneverse", "a ghost"]],
    }
    three_dff.write_text(json.dumps({house: entries, "NoSuchHouse": {"5": [["obj", "x"]]}}))
    refer = tmp_path / "SceneVerse" / "HM3D" / "annotations" / "refer"
    refer.mkdir()
    record = {"item_id": "r0", "scan_id": truth.scene_id, "target_id": 5, "utterance": "the office  chair by the bed"}
    (refer / "ssg_ref_rel2_template.json").write_text(json.dumps([record | {"anchor_ids": [6]}]))

    args = ["ingest", "hm3d", str(synth.root), "--out", str(tmp_path / "ds"), "--no-progress"]
    result = CliRunner().invoke(
        app, [*args, "--annotations-3dff", str(three_dff), "--sceneverse", str(tmp_path / "SceneVerse")]
    )
    assert result.exit_code == 0, result.output
    got = {
        (d["text"], d["instance_id"], tuple(d["anchor_instance_ids"]), d["source"], d["target_category"])
        for d in DatasetReader(tmp_path / "ds").descriptions(truth.scene_id)
    }
    assert got == {
        (
            "the office  chair by the bed",
            chair.instance_id,
            (bed.instance_id,),
            "sceneverse/ssg_ref_rel2_template",
            "chair",
        ),
        ("a black office chair", chair.instance_id, (), "3dff/obj", "chair"),
        ("the bed", bed.instance_id, (), "sceneverse", "bed"),
    }
    saved = json.loads((tmp_path / "ds" / "reports" / "ingest-hm3d.json").read_text())
    language = {
        (e["action"], e["reason"], e["file"], e["count"]) for e in saved["entries"] if e["item"] == "annotation"
    }
    assert {
        ("skipped", "malformed_record", str(three_dff), 1),  # ["broken"]: no text
        ("flagged", "opaque_tag", str(three_dff), 1),  # "obj"
        ("skipped", "no_crosswalk", str(semantic_pth), 1),  # SceneVerse object 9
        ("skipped", "joined_once", "hm3d", 1),  # the chair referral, in both files
    } <= language
    assert saved["scenes_written"] == [truth.scene_id]
