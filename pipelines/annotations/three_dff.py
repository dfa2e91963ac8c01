"""The reference trainer's language files, ``3dff_<source>_annotations.json`` -> one scene's `Description`s.

In: a ``3dff_{scannet,structured3d,hm3d}_annotations.json`` file, ``{scene_id: {str(instance_id): [entry,
...]}}``, where an entry is ``[tag, text]``, and a scene id. `g3dlf-data export-reference` writes
``tag = "<granularity>/<source>"`` (``"referral/scanrefer"``, ``"referral/sceneverse/ssg_ref_rel2_template"``);
in the g3D-LF authors' own files the tag is undocumented, so a tag that does not start with one of our
granularities is kept whole as the source ``3dff/<tag>`` with granularity ``referral`` (flagged ``opaque_tag``).
Out: the scene's descriptions in file order, ``description_id = <file stem>:<scene>/<instance>#<k>`` (k: the
entry's position in its instance's list), ``instance_id`` the key as an int. The file holds no anchors, target
categories or scene captions. Unusable entries (a key that is not an id, an entry without text) are skipped and
reported (``malformed_record``); a file that is not a JSON object of objects is an `InputError` naming it.

The whole file is parsed once per process (`_parsed`, keyed by path, size and modification time), since every
scene of an ingest reads its own part of the same file.
"""

from __future__ import annotations

from functools import lru_cache

from g3dlf_data.dataset.report import SceneReport
from g3dlf_data.errors import InputError
from g3dlf_data.scan.scene import GRANULARITIES, Description
from g3dlf_data.storage import StoragePath, as_path
from pipelines.annotations.scanrefer import SkippedRecords, parse_object_id, read_json

OPAQUE_GRANULARITY = "referral"  # what an entry whose tag names no granularity is taken for
OPAQUE_SOURCE_PREFIX = "3dff/"
MAX_LISTED_TAGS = 5


@lru_cache(maxsize=4)
def _parsed(location: str, size: int, mtime: float) -> dict:
    """The parsed file (size and mtime key the cache, so a rewritten file is read again)."""
    path = as_path(location)
    content = read_json(path)
    if not isinstance(content, dict):
        raise InputError(
            path,
            f"expected a JSON object {{scene_id: {{instance_id: [[tag, text], ...]}}}}, found a JSON "
            f"{type(content).__name__}",
            "pass the 3dff_<source>_annotations.json of the reference data/ folder",
        )
    return content


def tag_parts(tag: object) -> tuple[str, str] | None:
    """``(granularity, source)`` of a ``"<granularity>/<source>"`` tag; None for any other tag."""
    if not isinstance(tag, str):
        return None
    granularity, separator, source = tag.partition("/")
    return (granularity, source) if separator and source and granularity in GRANULARITIES else None


def read_3dff_scene(path: StoragePath, scene_id: str, report: SceneReport) -> list[Description]:
    """The descriptions of ``scene_id`` in one 3dff file ([] when the file has no entry for the scene)."""
    path = as_path(path)
    stat = path.stat()
    scene_entry = _parsed(str(path), stat.st_size, stat.st_mtime).get(scene_id)
    if scene_entry is None:
        return []
    skipped = SkippedRecords(path)
    if not isinstance(scene_entry, dict):
        skipped.add(
            "malformed_record", 0, f"{scene_id}: expected an object of instance ids, found {type(scene_entry).__name__}"
        )
        skipped.report_to(report)
        return []
    descriptions: list[Description] = []
    opaque: dict[str, int] = {}
    index = -1
    for key, entries in scene_entry.items():
        instance_id = parse_object_id(key)
        if instance_id is None or not isinstance(entries, list):
            index += 1
            skipped.add("malformed_record", index, f"{scene_id}/{key}: expected an instance id with a list of entries")
            continue
        for k, entry in enumerate(entries):
            index += 1
            if not isinstance(entry, list) or len(entry) < 2 or not isinstance(entry[1], str) or not entry[1].strip():
                skipped.add("malformed_record", index, f"{scene_id}/{key}[{k}]: expected [tag, text], found {entry!r}")
                continue
            parts = tag_parts(entry[0])
            if parts is None:
                tag = str(entry[0])
                opaque[tag] = opaque.get(tag, 0) + 1
                parts = (OPAQUE_GRANULARITY, OPAQUE_SOURCE_PREFIX + tag)
            descriptions.append(
                Description(
                    description_id=f"{path.stem}:{scene_id}/{instance_id}#{k}",
                    text=entry[1],
                    granularity=parts[0],
                    source=parts[1],
                    instance_id=instance_id,
                )
            )
    skipped.report_to(report)
    if opaque:
        tags = sorted(opaque, key=lambda t: -opaque[t])
        shown = ", ".join(repr(t) for t in tags[:MAX_LISTED_TAGS]) + (" ..." if len(tags) > MAX_LISTED_TAGS else "")
        report.flag(
            "annotation",
            "opaque_tag",
            path,
            sum(opaque.values()),
            f"entry tags not of the form <granularity>/<source> ({shown}): kept as {OPAQUE_GRANULARITY} with source "
            f"{OPAQUE_SOURCE_PREFIX}<tag>",
        )
    return descriptions
