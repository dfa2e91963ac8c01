"""Picture helpers: colours, label rasters, text panels, composition, the episode picture and the scene BEV."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from g3dlf_data.inspection.pictures import (
    EMPTY_COLOR,
    PALETTE,
    UNANNOTATED_COLOR,
    draw_scene_bev,
    instance_colors,
    label_grid,
    label_image,
    render_episode,
    side_by_side,
    stacked,
    text_panel,
)
from g3dlf_data.training.episodes import EpisodePlan, EpisodeSampler
from tests.g3dlf_data.training.test_episodes import write_room_dataset


def count_color(image: np.ndarray, color) -> int:
    return int((image == np.asarray(color, np.uint8)).all(-1).sum())


def test_instance_colours_are_stable_distinct_and_grey_for_unannotated():
    ids = np.array([[0, 1, 2], [-1, 19, 3]])
    colors = instance_colors(ids)
    assert colors.shape == (2, 3, 3) and colors.dtype == np.uint8
    assert colors[1, 0].tolist() == list(UNANNOTATED_COLOR) and colors[1, 1].tolist() == PALETTE[0].tolist()
    assert len({tuple(c) for c in instance_colors(np.arange(len(PALETTE)))}) == len(PALETTE)
    assert np.array_equal(instance_colors(np.array(7)), PALETTE[7])


def test_label_image_and_grid():
    grid = np.array([[3, -1], [-1, 4]])
    occupied = np.array([[True, True], [False, True]])
    image = label_image(grid, occupied)
    assert image[0, 0].tolist() == PALETTE[3].tolist() and image[0, 1].tolist() == list(UNANNOTATED_COLOR)
    assert image[1, 0].tolist() == list(EMPTY_COLOR)
    drawn = np.asarray(label_grid(grid, occupied, cell_px=20))
    assert drawn.shape == (40, 40, 3)
    assert drawn[3, 3].tolist() == PALETTE[3].tolist() and drawn[23, 23].tolist() == PALETTE[4].tolist()
    assert (drawn[5:15, 25:35] != np.asarray(UNANNOTATED_COLOR)).any()  # the '-' is written in the grey cell


def test_text_panel_wraps_swatches_and_truncates():
    short = text_panel(["one line"], 200)
    long = text_panel(["word " * 60], 200)
    assert long.width == short.width == 200 and long.height > 3 * short.height
    swatch = np.asarray(text_panel([("chair", (1, 200, 3))], 200))
    assert count_color(swatch, (1, 200, 3)) > 50
    assert text_panel(["line"] * 200, 200, max_height=120).height == 120


def test_composition_sizes():
    a, b = Image.new("RGB", (10, 20)), Image.new("RGB", (30, 5))
    assert side_by_side([a, b], gap=4).size == (44, 20) and stacked([a, b], gap=4).size == (30, 29)


@pytest.fixture(scope="module")
def room_episode(tmp_path_factory):
    dataset = write_room_dataset(tmp_path_factory.mktemp("pictures") / "dataset")
    return EpisodeSampler(dataset).build(EpisodePlan(0, "room0", 0, (40, 50), 30))


def test_episode_picture_uses_one_colour_per_instance_in_every_panel(room_episode, tmp_path):
    path = render_episode(room_episode, tmp_path / "ep.png")
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape[0] > 600 and image.shape[1] > 1200 and not list(tmp_path.glob(".*.partial"))
    chair, wall, plant = PALETTE[3], PALETTE[5], PALETTE[7]
    chair_cells = int((room_episode.bev.instance == 3).sum())
    # 10 chair rays (32 px grid cells) + dots on the view + BEV cells (3x3 px each) + legend swatch
    assert count_color(image, chair) > 10 * 20 * 20 + chair_cells * 4
    assert count_color(image, wall) > 89 * 20 * 20
    assert (
        count_color(image, plant) >= int((room_episode.bev.instance == 7).sum()) * 9
    )  # BEV only: not seen in the view


def test_scene_bev_highlights_matches(tmp_path):
    from tests.g3dlf_data.training.test_episodes import grid_box

    one, two = grid_box((0, 0, 0), (1, 1, 0.5), 0.05), grid_box((3, 0, 0), (4, 1, 0.8), 0.05)
    ceiling = grid_box((-0.5, -0.5, 2.5), (4.5, 1.5, 2.5), 0.05)
    xyz = np.concatenate([one, two, ceiling])
    ids = np.concatenate([np.full(len(one), 1), np.full(len(two), 2), np.full(len(ceiling), 9)])
    path = draw_scene_bev(xyz, ids, {1: "chair", 2: "table"}, {1}, tmp_path / "scene.png", z_max=2.0, max_side_px=400)
    image = np.asarray(Image.open(path).convert("RGB"))
    # extent after the z cut: x 0..4, y 0..1 at 0.05 m -> 81 x 21 cells, enlarged 4x; y grows upwards
    factor = 400 // 81

    def pixel(x, y):
        return image[int((20 - y / 0.05) * factor) + 1, int(x / 0.05 * factor) + 1]

    assert pixel(0.2, 0.2).tolist() == PALETTE[1].tolist()  # highlighted: full colour
    # others faded towards white; the ceiling above z_max would otherwise be the highest point everywhere
    assert pixel(3.2, 0.2).tolist() == (PALETTE[2] * np.float32(0.3) + np.float32(255 * 0.7)).astype(np.uint8).tolist()


def test_scene_bev_of_an_empty_scene_still_draws(tmp_path):
    path = draw_scene_bev(np.zeros((0, 3)), np.zeros(0, np.int32), {}, {4}, tmp_path / "empty.png", title="nothing")
    assert Image.open(path).size[0] > 300


def test_episode_picture_frames_the_region_crop(tmp_path):
    from dataclasses import replace

    from g3dlf_data.inspection.pictures import _region_line
    from g3dlf_data.training.episodes import EpisodeConfig

    dataset = write_room_dataset(tmp_path / "dataset")
    plan = EpisodePlan(0, "room0", 0, (40, 50), 30)
    plain = EpisodeSampler(dataset).build(plan)
    cropped = EpisodeSampler(dataset, replace(EpisodeConfig(), region_crop_sources=("scannet",))).build(plan)
    assert "region crop: none" in _region_line(plain)
    assert _region_line(cropped).startswith(f"region crop: instance {cropped.region.instance_id} (")
    a = np.asarray(Image.open(render_episode(plain, tmp_path / "a.png")).convert("RGB"))
    b = np.asarray(Image.open(render_episode(cropped, tmp_path / "b.png")).convert("RGB"))
    assert a.shape == b.shape and (a != b).any(axis=-1).sum() > 500  # the frames on the view and the BEV
