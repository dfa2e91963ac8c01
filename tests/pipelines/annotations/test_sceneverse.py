"""SceneVerse language and point-cloud readers, on fixtures written as the release writes them."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from g3dlf_data.dataset.report import SceneReport
from g3dlf_data.errors import InputError
from g3dlf_data.scan.scene import Instance
from pipelines.annotations.scanrefer import SpilledDescriptions
from pipelines.annotations.sceneverse import check_scannet_crosswalk, read_sceneverse_language, read_sceneverse_scan


def write_json(path, content):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content), encoding="utf-8")


def write_jsonl(path, records, line_end="\n"):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes("".join(json.dumps(record) + line_end for record in records).encode("utf-8"))


@pytest.fixture()
def scannet_root(tmp_path):
    refer = tmp_path / "SceneVerse" / "ScanNet" / "annotations" / "refer"
    write_jsonl(
        refer / "scanrefer.jsonl",
        [
            {
                "item_id": "scanrefer_val_000000",
                "scan_id": "scene0011_00",
                "target_id": 12,
                "instance_type": "coffee table",
                "utterance": "the table in front of the couch.",
                "tokens": ["the", "table"],
                "enc_tokens": [101, 1996, 102],
                "ann_id": "0",
            },
            {
                "item_id": "scanrefer_val_000001",
                "scan_id": "scene0011_00",
                "target_id": 3,
                "instance_type": "chair",
                "utterance": "a chair by the window.",
                "ann_id": "0",
            },
        ],
        line_end="\r\n",
    )
    write_jsonl(
        refer / "sr3d.jsonl",
        [
            {
                "item_id": "sr3d_000004",
                "stimulus_id": "scene0011_00-chair-2-3-4",
                "scan_id": "scene0011_00",
                "instance_type": "chair",
                "target_id": 3,
                "utterance": "the chair closest to the desk",
                "coarse_reference_type": "horizontal",
                "reference_type": "closest",
                "anchors_types": ["desk"],
                "anchor_ids": ["7"],
                "correct_guess": True,
            }
        ],
    )
    write_json(
        refer / "ssg_ref_rel2_template.json",
        [
            {
                "item_id": "rel2_0",
                "scan_id": "scene0011_00",
                "target_id": 3,
                "instance_type": "chair",
                "utterance": "the chair that is near the desk",
                "anchor_ids": [7, 9],
            },
            {
                "scan_id": "ScanNet_scene0022_00",
                "target_id": 1,
                "instance_type": "bed",
                "utterance": "the bed under the lamp",
            },
        ],
    )
    write_json(
        refer / "ssg_obj_caption_gpt.json",
        [
            {
                "item_id": "cap_0",
                "scan_id": "scene0011_00",
                "target_id": "12",
                "instance_type": "coffee table",
                "utterance": "A low wooden coffee table.",
            }
        ],
    )
    write_json(
        refer / "scene_cap.json",
        [
            {"scene_id": "scene0011_00", "answers": ["A living room with a couch.", "A cosy lounge."]},
            {"scene_id": "scene0022_00", "answers": ["A bedroom."]},
        ],
    )
    write_json(refer / "multi3drefer.json", [])
    write_json(tmp_path / "SceneVerse" / "ScanNet" / "annotations" / "qa" / "ScanQA_v1.0_val.json", [])
    return tmp_path / "SceneVerse"


def by_id(descriptions_by_scene):
    return {d.description_id: d for descriptions in descriptions_by_scene.values() for d in descriptions}


def test_reads_scannet_language(scannet_root):
    report = SceneReport("")
    by_scene = read_sceneverse_language(scannet_root, "ScanNet", report)

    assert sorted(by_scene) == ["scene0011_00", "scene0022_00"]
    assert len(by_scene["scene0011_00"]) == 7 and len(by_scene["scene0022_00"]) == 2
    descriptions = by_id(by_scene)
    table = descriptions["sceneverse/scanrefer:scanrefer_val_000000"]
    assert (table.instance_id, table.granularity, table.source) == (12, "referral", "sceneverse/scanrefer")
    assert table.text == "the table in front of the couch." and table.target_category == "coffee table"
    sr3d = descriptions["sceneverse/sr3d:sr3d_000004"]
    assert (sr3d.instance_id, sr3d.anchor_instance_ids) == (3, [7])
    assert descriptions["sceneverse/ssg_ref_rel2_template:rel2_0"].anchor_instance_ids == [7, 9]
    (bed,) = [d for d in by_scene["scene0022_00"] if d.granularity == "referral"]
    assert bed.description_id == "sceneverse/ssg_ref_rel2_template:#1"  # no item_id: index-based
    assert bed.instance_id == 1 and bed.anchor_instance_ids == []
    caption = descriptions["sceneverse/ssg_obj_caption_gpt:cap_0"]
    assert (caption.instance_id, caption.granularity) == (12, "object_caption")  # "12" -> 12
    lounge = descriptions["sceneverse/scene_cap:scene0011_00#1"]
    assert (lounge.text, lounge.granularity, lounge.instance_id) == ("A cosy lounge.", "scene_caption", None)
    assert descriptions["sceneverse/scene_cap:scene0022_00#0"].text == "A bedroom."
    (unread,) = report.entries
    assert (unread.action, unread.item, unread.reason) == ("flagged", "file", "unread_file")
    assert unread.file.endswith("refer/multi3drefer.json")


def test_accepts_the_dataset_folder_itself(scannet_root):
    from_parent = read_sceneverse_language(scannet_root, "ScanNet", SceneReport(""))
    from_dataset = read_sceneverse_language(scannet_root / "ScanNet", "ScanNet", SceneReport(""))
    assert by_id(from_dataset).keys() == by_id(from_parent).keys()


def test_reads_other_dataset_layout(tmp_path):
    annotations = tmp_path / "3RScan" / "annotations"
    scan_id = "0cac7578-8d6f-2d13-8c2d-bfa7a04f8af3"
    write_json(annotations / "scene_cap.json", {f"3RScan_{scan_id}": {"captions": ["A small kitchen."]}})
    write_json(
        annotations / "ssg_ref_chain_gpt.json",
        [
            {
                "item_id": "chain_5",
                "scan_id": f"3RScan_{scan_id}",
                "target_id": "21",
                "instance_type": "sink",
                "utterance": "the sink beside the stove",
            }
        ],
    )
    write_json(
        annotations / "anno.json",
        [{"item_id": "anno_0", "scan_id": scan_id, "target_id": 4, "instance_type": "stove", "utterance": "the stove"}],
    )
    (annotations / "splits").mkdir()
    (annotations / "splits" / "train_split.txt").write_text(scan_id)
    report = SceneReport("")

    by_scene = read_sceneverse_language(tmp_path, "3RScan", report)

    assert list(by_scene) == [scan_id]
    assert [(d.description_id, d.granularity, d.instance_id, d.text) for d in by_scene[scan_id]] == [
        ("sceneverse/anno:anno_0", "referral", 4, "the stove"),
        (f"sceneverse/scene_cap:{scan_id}#0", "scene_caption", None, "A small kitchen."),
        ("sceneverse/ssg_ref_chain_gpt:chain_5", "referral", 21, "the sink beside the stove"),
    ]
    assert report.entries == []


def test_skips_and_reports_unusable_records(tmp_path):
    refer = tmp_path / "ScanNet" / "annotations" / "refer"
    write_json(
        refer / "ssg_ref_star_gpt.json",
        [
            {"item_id": "ok", "scan_id": "scene0000_00", "target_id": 1, "utterance": "the sofa"},
            {"item_id": "no_text", "scan_id": "scene0000_00", "target_id": 1},
            {"item_id": "bad_target", "scan_id": "scene0000_00", "target_id": "sofa", "utterance": "a sofa"},
            {"item_id": "no_target", "scan_id": "scene0000_00", "utterance": "a sofa"},
            {"item_id": "ok", "scan_id": "scene0000_00", "target_id": 2, "utterance": "again"},
        ],
    )
    write_json(refer / "scene_cap.json", [{"scene_id": "scene0000_00", "answers": ["A room.", 5]}, "junk"])
    report = SceneReport("")

    by_scene = read_sceneverse_language(tmp_path, "ScanNet", report)

    assert [d.description_id for d in by_scene["scene0000_00"]] == [
        "sceneverse/scene_cap:scene0000_00#0",
        "sceneverse/ssg_ref_star_gpt:ok",
    ]
    counts = {(e.file.rsplit("/", 1)[-1], e.reason): e for e in report.entries}
    malformed = counts[("ssg_ref_star_gpt.json", "malformed_record")]
    assert malformed.count == 3 and malformed.action == "skipped"
    assert "record 1: missing or empty utterance" in malformed.detail
    assert "record 2: target_id 'sofa' is not a non-negative integer" in malformed.detail
    assert "record 3: missing target_id" in malformed.detail
    assert counts[("ssg_ref_star_gpt.json", "duplicate_record")].count == 1
    assert counts[("scene_cap.json", "malformed_record")].count == 2


def _rel2_record(i: int, ids: int) -> dict:
    return {"item_id": f"r{i % ids}", "scan_id": f"scene{i % 100:04d}_00", "target_id": i % 40, "utterance": f"a {i}"}


def test_reading_into_a_store_gives_the_same_records_and_report(scannet_root, tmp_path):
    """Spilled as they are decoded (the ingest driver's way), every scan's records and every report entry are what
    reading into memory gives, repeated ids included."""
    write_json(
        tmp_path / "dup" / "ScanNet" / "annotations" / "refer" / "ssg_ref_rel2_template.json",
        [_rel2_record(i, 7) for i in range(30)],
    )
    for root in (scannet_root, tmp_path / "dup"):
        in_memory, spilled = SceneReport(""), SceneReport("")
        expected = read_sceneverse_language(root, "ScanNet", in_memory)
        store = SpilledDescriptions()
        assert read_sceneverse_language(root, "ScanNet", spilled, store) is store
        assert dict(store.items()) == expected and spilled.entries == in_memory.entries
    [duplicate] = [e for e in spilled.entries if e.reason == "duplicate_record"]
    assert duplicate.count == 23 and sum(map(len, expected.values())) == 7


def test_reading_into_a_store_never_holds_the_records(tmp_path, monkeypatch):
    """SceneVerse is the largest language source (millions of records): read for an ingest, a JSON file is decoded
    a piece at a time and every record spilled, so the peak is a few dozen bytes a record, not the records."""
    import tracemalloc

    from pipelines.annotations import scanrefer

    records = [_rel2_record(i, 1 << 30) for i in range(20000)]
    write_json(tmp_path / "ScanNet" / "annotations" / "refer" / "ssg_ref_rel2_template.json", records)
    monkeypatch.setattr(scanrefer, "JSON_CHUNK_CHARS", 1 << 16)
    read_sceneverse_language(tmp_path, "ScanNet", SceneReport(""), SpilledDescriptions())  # imports out of the count
    tracemalloc.start()
    store = SpilledDescriptions()
    read_sceneverse_language(tmp_path, "ScanNet", SceneReport(""), store)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert store.count("scene0007_00") == 200 and len(store) == 100
    assert peak / len(records) < 80, peak / len(records)


def test_malformed_jsonl_line_is_skipped_and_reported_with_its_line(tmp_path):
    path = tmp_path / "ScanNet" / "annotations" / "refer" / "nr3d.jsonl"
    path.parent.mkdir(parents=True)
    path.write_bytes(
        b'{"item_id": "nr3d_000000", "scan_id": "scene0000_00", "target_id": 1, "utterance": "a"}\r\n'
        b'\r\n{"item_id": "nr3d_000001", "scan_id": "scene0000_00", "target_id": 1,\r\n'
        b'{"item_id": "nr3d_000002", "scan_id": "scene0000_00", "target_id": 2, "utterance": "b"}\n'
    )
    report = SceneReport("")

    by_scene = read_sceneverse_language(tmp_path, "ScanNet", report)

    assert [(d.description_id, d.instance_id, d.text) for d in by_scene["scene0000_00"]] == [
        ("sceneverse/nr3d:nr3d_000000", 1, "a"),
        ("sceneverse/nr3d:nr3d_000002", 2, "b"),
    ]
    [entry] = report.entries
    assert (entry.action, entry.item, entry.reason, entry.file, entry.count) == (
        "skipped",
        "annotation",
        "malformed_record",
        str(path),
        1,
    )
    assert entry.detail.startswith("record 1: line 3, column ")
    assert "malformed JSON" in entry.detail


def test_missing_dataset_folder(tmp_path):
    with pytest.raises(InputError, match="no SceneVerse HM3D/ folder") as caught:
        read_sceneverse_language(tmp_path, "HM3D", SceneReport(""))
    assert caught.value.path == str(tmp_path)


def write_scan(root, dataset, scan_id, points, labels):
    scan_data = root / dataset / "scan_data"
    for folder, content in (("pcd_with_global_alignment", points), ("instance_id_to_label", labels)):
        (scan_data / folder).mkdir(parents=True, exist_ok=True)
        torch.save(content, scan_data / folder / f"{scan_id}.pth")


XYZ = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.5], [1.5, 2.0, 0.75], [3.0, -1.0, 2.0]])
RGB = np.array([[255.0, 0.0, 0.0], [0.0, 128.0, 0.0], [10.0, 20.0, 30.0], [0.0, 0.0, 0.0]])


def test_reads_scannet_four_tuple(tmp_path):
    instance = np.array([0, 2, 2, -100], dtype=np.int64)
    semantic = np.array([5, 7, 7, 0], dtype=np.int64)
    write_scan(tmp_path, "ScanNet", "scene0011_00", (XYZ, RGB, semantic, instance), {0: "chair", 1: "table", 2: "door"})

    scan = read_sceneverse_scan(tmp_path, "ScanNet", "scene0011_00")

    np.testing.assert_array_equal(scan.xyz, XYZ)
    np.testing.assert_array_equal(scan.rgb, RGB)
    assert scan.instance.dtype == np.int64 and scan.instance.tolist() == [0, 2, 2, -100]
    assert scan.labels == {0: "chair", 1: "table", 2: "door"}
    assert scan.unlabeled_value == -100
    assert scan.object_mask().tolist() == [True, True, True, False]


@pytest.mark.parametrize("dataset, unlabeled", [("Structured3D", -1.0), ("MultiScan", 0.0)])
def test_reads_three_tuple_with_float_instance(tmp_path, dataset, unlabeled):
    instance = np.array([4.0, unlabeled, 9.0, 4.0])
    write_scan(tmp_path, dataset, "scan_a", (XYZ, RGB, instance), {np.int64(4): "bed", np.int64(9): "lamp"})

    scan = read_sceneverse_scan(tmp_path / dataset, dataset, "scan_a")

    assert scan.instance.dtype == np.int64 and scan.instance.tolist() == [4, int(unlabeled), 9, 4]
    assert scan.labels == {4: "bed", 9: "lamp"} and scan.unlabeled_value == int(unlabeled)
    assert scan.object_mask().tolist() == [True, False, True, True]


@pytest.mark.parametrize(
    "points, labels, bad_file, problem",
    [
        ((XYZ[:, :2], RGB, np.zeros(4)), {}, "pcd", "element [0] of the point tuple has shape (4, 2)"),
        ((XYZ, RGB, np.array([0.5, 1.0, 1.0, 2.0])), {}, "pcd", "1 per-point instance id(s) are not whole numbers"),
        ((XYZ, RGB[:3], np.zeros(4)), {}, "pcd", "point arrays disagree in length"),
        ({"xyz": XYZ}, {}, "pcd", "expected a 3- or 4-tuple"),
        ((XYZ, RGB, np.zeros(4)), [(0, "chair")], "labels", "expected a dict of instance id -> label, found a list"),
        ((XYZ, RGB, np.zeros(4)), {"x": "chair"}, "labels", "entry 'x'"),
    ],
)
def test_bad_scan_files(tmp_path, points, labels, bad_file, problem):
    write_scan(tmp_path, "3RScan", "s1", points, labels)
    folder = "pcd_with_global_alignment" if bad_file == "pcd" else "instance_id_to_label"
    with pytest.raises(InputError) as caught:
        read_sceneverse_scan(tmp_path, "3RScan", "s1")
    assert caught.value.path == str(tmp_path / "3RScan" / "scan_data" / folder / "s1.pth")
    assert problem in caught.value.problem


def test_missing_scan_file(tmp_path):
    write_scan(tmp_path, "ScanNet", "scene0000_00", (XYZ, RGB, np.zeros(4)), {})
    with pytest.raises(InputError, match="file not found") as caught:
        read_sceneverse_scan(tmp_path, "ScanNet", "scene0001_00")
    assert caught.value.path.endswith("pcd_with_global_alignment/scene0001_00.pth")


class SystemCall:
    def __reduce__(self):
        return (os.system, ("touch sceneverse-marker",))


def test_scan_naming_other_globals_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_scan(tmp_path, "ScanNet", "scene0000_00", (XYZ, RGB, SystemCall()), {})
    with pytest.raises(InputError, match="refusing to unpickle posix.system"):
        read_sceneverse_scan(tmp_path, "ScanNet", "scene0000_00")
    assert not (tmp_path / "sceneverse-marker").exists()


def test_scannet_crosswalk(tmp_path):
    write_scan(
        tmp_path,
        "ScanNet",
        "scene0011_00",
        (XYZ, RGB, np.zeros(4, dtype=np.int64), np.array([0, 1, 2, 5])),
        {0: "chair", 1: "Coffee  Table", 2: "door", 5: "lamp", 6: "rug"},
    )
    scan = read_sceneverse_scan(tmp_path, "ScanNet", "scene0011_00")
    instances = [
        Instance(0, "chair", "chair"),
        Instance(1, "coffee table", "table"),
        Instance(2, "window", "window"),
        Instance(3, "bed", "bed"),
    ]
    report = SceneReport("scene0011_00")

    labels_file = "ScanNet/scan_data/instance_id_to_label/scene0011_00.pth"
    crosswalk = check_scannet_crosswalk(scan, instances, report, labels_file)

    assert crosswalk == {0: 0, 1: 1, 2: 2}
    entries = {e.reason: e for e in report.entries}
    unknown, mismatch = entries["sceneverse_unknown_instance"], entries["sceneverse_label_mismatch"]
    assert (unknown.action, unknown.item, unknown.count) == ("flagged", "instance", 2)
    assert unknown.detail == "5 (lamp), 6 (rug)"
    assert mismatch.count == 1 and mismatch.detail == "2: sceneverse 'door' vs ours 'window'"
    assert mismatch.file == labels_file
