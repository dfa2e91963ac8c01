"""Synthetic HM3D writer: release layouts, semantic.txt quirks, glb contents (unlit, NEAREST, JPEG, Y-up nodes), truth,
determinism."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh

from g3dlf_data.scan.mesh_raycast import load_glb
from g3dlf_data.synth.hm3d import SHORT_HEX_COLOR, write_hm3d


def gltf_json(path) -> dict:
    data = path.read_bytes()
    length = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20 : 20 + length])


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return write_hm3d(tmp_path_factory.mktemp("hm3d"), scenes=2, seed=5, first_number=799)


def test_flat_layout_names_and_splits(synth):
    first, second = synth.scenes
    assert first.scene_id.startswith("00799-") and len(first.hm3d_id) == 11 and first.split == "train"
    assert second.scene_id.startswith("00800-") and second.split == "val"
    assert first.glb == synth.root / first.scene_id / f"{first.hm3d_id}.glb"
    assert first.semantic_txt.parent == first.glb.parent == first.semantic_glb.parent


def test_release_layout_splits_rgb_and_semantic_folders(tmp_path):
    scene = write_hm3d(tmp_path, layout="release", first_number=905).scenes[0]
    assert scene.glb.parent == tmp_path / "hm3d-test-glb-v0.2" / scene.scene_id
    assert (
        scene.semantic_glb.parent
        == scene.semantic_txt.parent
        == tmp_path / "hm3d-test-semantic-annots-v0.2" / scene.scene_id
    )


def test_semantic_txt_has_header_comma_name_short_hex_and_empty_line(synth):
    scene = synth.scenes[0]
    lines = scene.semantic_txt.read_text().split("\n")
    assert lines[0] == "HM3D Semantic Annotations"
    cabinet = scene.object("kitchen cabinet")
    assert f'{cabinet.instance_id},A0B0C,"kitchen cabinet",1' in lines and cabinet.color == SHORT_HEX_COLOR
    chair = scene.object("chair, office")
    assert any(line.endswith(',"chair, office",0') and line.startswith(f"{chair.instance_id},") for line in lines)
    assert "" in lines[1:-1]
    listed = {int(line.split(",")[0]) for line in lines[1:] if line}
    assert listed == {o.instance_id for o in scene.objects if o.in_txt}
    assert not scene.object("lamp").has_surface and scene.object("lamp").in_txt  # listed, never painted
    assert not scene.object("clutter").in_txt and scene.object("clutter").has_surface  # painted, never listed


def test_crlf_variant(tmp_path):
    data = write_hm3d(tmp_path, crlf=True).scenes[0].semantic_txt.read_bytes()
    assert data.startswith(b"HM3D Semantic Annotations\r\n") and data.count(b"\n") == data.count(b"\r\n")


def test_semantic_glb_is_unlit_nearest_with_black_and_unique_colours(synth):
    scene = synth.scenes[0]
    gltf = gltf_json(scene.semantic_glb)
    assert "KHR_materials_unlit" in gltf["extensionsUsed"]
    assert all("KHR_materials_unlit" in m["extensions"] for m in gltf["materials"])
    assert gltf["samplers"][0]["magFilter"] == gltf["samplers"][0]["minFilter"] == 9728
    assert gltf["images"][0]["mimeType"] == "image/png"
    texture = load_glb(scene.semantic_glb).textures[0]
    colours = {tuple(c) for c in texture.reshape(-1, 3).tolist()}
    painted = [o for o in scene.objects if o.has_surface]
    assert (0, 0, 0) in colours and scene.object("ceiling").color == (0, 0, 0)
    assert {o.color for o in painted} <= colours
    assert len({o.color for o in scene.objects if o.color != (0, 0, 0)}) == len(scene.objects) - 1  # unique per object


def test_rgb_glb_has_two_jpeg_textured_nodes_stored_y_up(synth):
    scene = synth.scenes[0]
    gltf = gltf_json(scene.glb)
    assert [i["mimeType"] for i in gltf["images"]] == ["image/jpeg", "image/jpeg"]
    assert len(gltf["nodes"]) == 2
    matrix = np.array(gltf["nodes"][0]["matrix"]).reshape(4, 4).T  # glTF matrices are column-major
    np.testing.assert_allclose(matrix[:3, :3] @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)  # stored +y is up
    stored_height = np.array(gltf["accessors"][gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["max"])
    assert stored_height[2] < 0.5  # the stored geometry runs along -z (Y-up), so z holds minus the house's y


def test_baked_geometry_is_z_up_and_matches_the_truth(synth):
    scene = synth.scenes[0]
    for path in (scene.glb, scene.semantic_glb):
        vertices = trimesh.load(path, force="mesh").vertices
        np.testing.assert_allclose(vertices.min(0), [-0.1, -0.1, 0.0], atol=1e-5)
        np.testing.assert_allclose(vertices.max(0), [7.1, 4.1, 2.6], atol=1e-5)
    assert load_glb(scene.glb).vertices.shape[0] > load_glb(scene.semantic_glb).vertices.shape[0]  # other topology
    rug = scene.object("rug")
    np.testing.assert_allclose([rug.aabb_min, rug.aabb_max], [[1, 1, 0], [3, 3, 0]])


def test_same_seed_same_bytes_other_seed_other_scene(tmp_path):
    a = write_hm3d(tmp_path / "a", seed=11).scenes[0]
    b = write_hm3d(tmp_path / "b", seed=11).scenes[0]
    c = write_hm3d(tmp_path / "c", seed=12).scenes[0]
    assert a.scene_id == b.scene_id != c.scene_id
    for name in ("glb", "semantic_glb", "semantic_txt"):
        assert getattr(a, name).read_bytes() == getattr(b, name).read_bytes()
    assert a.object("bed").color != c.object("bed").color


def test_dataset_config_declares_z_up(synth):
    attributes = json.loads(synth.dataset_config.read_text())["stages"]["default_attributes"]
    assert (
        attributes["up"] == [0, 0, 1]
        and attributes["front"] == [0, 1, 0]
        and attributes["has_semantic_textures"] is True
    )
