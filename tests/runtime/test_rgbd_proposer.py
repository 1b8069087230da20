"""The depth proposer on synthetic depth: boxes and a ring standing on a tilted plane, seen by a pinhole camera."""

import numpy as np
import pytest
import torch

pytest.importorskip("open3d")


from helpers.full_masks import full_masks

from cnos_runtime.config import ClassicalConfig, RgbdConfig
from cnos_runtime.errors import CnosError
from cnos_runtime.proposals import PROPOSERS, boxes_from_masks, build_proposer

TABLE = (150, 140, 120)
# name: (rows, cols, height above the table in mm, colour). `blue` and `green` touch and are equally tall.
OBJECTS = {
    "red": ((40, 100), (40, 100), 60.0, (200, 40, 40)),
    "blue": ((130, 200), (60, 110), 40.0, (40, 60, 200)),
    "green": ((130, 200), (110, 170), 40.0, (40, 180, 60)),
    "grey": ((50, 110), (200, 280), 80.0, (120, 120, 120)),
    "ring": ((150, 215), (220, 285), 30.0, (230, 200, 40)),  # a square ring; its centre shows the table
}
RING_CENTRE = np.s_[170:195, 240:265]


def tabletop(width=320, objects=OBJECTS, tilt=20.0):
    """RGB, depth (mm, 0 = missing), K and true masks: a table plane 600 mm away, tilted by `tilt` degrees,
    and each object's top face `height` mm above it (depth traced along each pixel's ray). Object rows and
    columns are given for a 320x240 image and scaled to `width`."""
    height, scale = width * 3 // 4, width / 320
    focal = 300.0 * scale
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    v, u = np.mgrid[0:height, 0:width]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((height, width))], axis=-1)
    normal = np.array([0.0, -np.sin(np.radians(tilt)), -np.cos(np.radians(tilt))])  # towards the camera

    def surface(above):  # depth of the plane `above` mm over the table, normal . X = above - 600
        return (above - 600.0) / (rays @ normal)

    depth = surface(0.0)
    image = np.full((height, width, 3), TABLE, np.float64)
    truth = {}
    for name, ((r0, r1), (c0, c1), above, colour) in objects.items():
        mask = np.zeros((height, width), bool)
        mask[round(r0 * scale) : round(r1 * scale), round(c0 * scale) : round(c1 * scale)] = True
        if name == "ring":
            mask[tuple(slice(round(s.start * scale), round(s.stop * scale)) for s in RING_CENTRE)] = False
        depth[mask] = surface(above)[mask]
        image[mask] = colour
        truth[name] = mask
    image = np.clip(image + np.random.default_rng(0).normal(0, 5, image.shape), 0, 255).astype(np.uint8)
    return image, depth.astype(np.float32), K, truth


def ious(proposals, truth: np.ndarray) -> torch.Tensor:
    truth = torch.from_numpy(truth)
    return proposals.regions.ious(truth).float()


def best_mask(proposals, truth: np.ndarray) -> np.ndarray:
    return full_masks(proposals.regions)[ious(proposals, truth).argmax()].numpy()


def test_each_object_is_proposed_and_touching_ones_are_cut_by_colour():
    image, depth, K, truth = tabletop()
    proposals = build_proposer("rgbd")(image, depth=depth, K=K)
    assert full_masks(proposals.regions).shape[1:] == image.shape[:2]
    assert torch.equal(proposals.boxes, boxes_from_masks(full_masks(proposals.regions)))
    for name, mask in truth.items():
        assert ious(proposals, mask).max() >= 0.95, name
    # blue and green are one cluster in 3D: proposed whole, and as colour parts that score less.
    pair = ious(proposals, truth["blue"] | truth["green"])
    assert pair.max() >= 0.95
    for name in ("blue", "green"):
        assert proposals.scores[ious(proposals, truth[name]).argmax()] < proposals.scores[pair.argmax()]
    # Nothing else: neither the table nor the ring's centre nor any surroundings.
    assert len(proposals) == len(truth) + 1


def test_without_colour_differences_touching_objects_stay_one_proposal():
    blue_twins = {**OBJECTS, "green": (*OBJECTS["green"][:3], OBJECTS["blue"][3])}
    image, depth, K, truth = tabletop(objects=blue_twins)
    proposals = build_proposer("rgbd")(image, depth=depth, K=K)
    assert ious(proposals, truth["blue"] | truth["green"]).max() >= 0.95
    assert ious(proposals, truth["green"]).max() < 0.6 and len(proposals) == len(truth) - 1


def test_missing_depth_inside_an_object_is_filled_but_a_hole_showing_the_table_is_not():
    image, depth, K, truth = tabletop()
    depth[60:80, 55:80] = 0  # the sensor saw nothing on part of the red box
    depth[40:100, 40:42] = 0  # nor along its left rim
    proposals = build_proposer("rgbd")(image, depth=depth, K=K)
    red = best_mask(proposals, truth["red"])
    assert red[60:80, 55:80].all() and red[40:100, 40:42].all()
    assert not best_mask(proposals, truth["ring"])[RING_CENTRE].any()


def test_the_inside_of_a_container_seen_through_its_opening_is_filled():
    image, depth, K, truth = tabletop()
    depth[RING_CENTRE] -= 20.0  # the ring becomes a cup: its bottom, about 18 mm high, behind its 30 mm rim
    proposals = build_proposer("rgbd")(image, depth=depth, K=K)
    cup = truth["ring"].copy()
    cup[RING_CENTRE] = True
    assert ious(proposals, cup).max() >= 0.95


def test_a_bare_table_and_a_floor_seen_through_a_hole_in_it_propose_nothing():
    image, depth, K, _ = tabletop(objects={})
    depth[100:140, 150:200] += 80.0  # the floor, 80 mm beyond the table
    assert len(build_proposer("rgbd")(image, depth=depth, K=K)) == 0


def test_large_images_are_clustered_small_and_masks_come_back_at_full_resolution():
    image, depth, K, truth = tabletop(width=640)
    proposals = build_proposer("rgbd", config=RgbdConfig(input_width=320))(image, depth=depth, K=K)
    assert full_masks(proposals.regions).shape[1:] == (480, 640)
    for name, mask in truth.items():
        assert ious(proposals, mask).max() >= 0.9, name


def test_the_same_input_gives_the_same_proposals():
    image, depth, K, _ = tabletop()
    proposer = build_proposer("rgbd")
    first, second = proposer(image, depth=depth, K=K), proposer(image, depth=depth, K=K)
    assert torch.equal(full_masks(first.regions), full_masks(second.regions))
    assert torch.equal(first.scores, second.scores)


@pytest.fixture(scope="module")
def tabletop_proposals():
    """Each proposer's proposals of the tabletop, called with context it may not use (scene and image ids)."""
    image, depth, K, _ = tabletop()
    native = ClassicalConfig(input_width=image.shape[1])  # classical's default enlarges it to 640 (15x the CPU)
    configs = {"classical": native, "rgbd+classical": (RgbdConfig(), native), "rgbd": None}
    return {name: build_proposer(name, config=config)(image, depth=depth, K=K, scene_id=1, image_id=0)
            for name, config in configs.items()}


def test_the_union_with_classical_keeps_every_rgbd_mask_and_no_duplicates(tabletop_proposals):
    rgbd, union, classical = (tabletop_proposals[name] for name in ("rgbd", "rgbd+classical", "classical"))
    assert PROPOSERS["rgbd+classical"].needs_depth
    assert len(rgbd) < len(union) <= len(rgbd) + len(classical)
    assert torch.equal(full_masks(union.regions)[: len(rgbd)], full_masks(rgbd.regions))
    grid = full_masks(union.regions)[:, ::4, ::4].flatten(1).float()
    inter = grid @ grid.T
    area = inter.diagonal()
    iou = inter / (area[:, None] + area[None, :] - inter).clamp(min=1)
    assert (iou.fill_diagonal_(0) < 0.85).all()


@pytest.mark.parametrize("name", ["classical", "rgbd+classical", "rgbd"])
def test_proposers_ignore_context_they_do_not_use(tabletop_proposals, name):
    assert len(tabletop_proposals[name]) > 0


def test_missing_or_bad_depth_and_intrinsics_are_clear_errors():
    image, depth, K, _ = tabletop()
    proposer = build_proposer("rgbd")
    assert PROPOSERS["rgbd"].needs_depth
    with pytest.raises(CnosError, match="needs depth and camera intrinsics"):
        proposer(image)
    with pytest.raises(CnosError, match="needs depth"):
        proposer(image, depth=depth)
    with pytest.raises(CnosError, match="depth is 160x240 but the image is 320x240"):
        proposer(image, depth=depth[:, :160], K=K)
    with pytest.raises(CnosError, match="K must be a finite 3x3 matrix"):
        proposer(image, depth=depth, K=K[:2])
    with pytest.raises(CnosError, match="singular or has non-positive focal lengths"):
        proposer(image, depth=depth, K=np.diag([0.0, 300.0, 1.0]))
    with pytest.raises(CnosError, match="uses no weights"):
        build_proposer("rgbd", weights="sam.pth")
    with pytest.raises(CnosError, match="min_height"):
        RgbdConfig(min_height=0.0)
