"""Proposal and detection masks kept cropped to their boxes: memory in proportion to the objects, not the image."""

import numpy as np
import pytest
import torch
from helpers.full_masks import full_masks
from PIL import Image

from cnos_runtime.batch import ImageJob, segment_images
from cnos_runtime.errors import CnosError
from cnos_runtime.masks import MaskRegions
from cnos_runtime.proposals import Proposals, boxes_from_masks, masks_to_size
from cnos_runtime.proposals.filter import filter_proposals


def blob_masks(count: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    """`count` bool masks [count, height, width], each a ragged rectangle somewhere in the image."""
    generator = torch.Generator().manual_seed(seed)
    masks = torch.zeros(count, height, width, dtype=torch.bool)
    for mask in masks:
        y, x = (int(torch.randint(0, limit - 4, (1,), generator=generator)) for limit in (height, width))
        h, w = (int(torch.randint(1, max(2, (limit - start) // 3), (1,), generator=generator))
                for limit, start in ((height, y), (width, x)))
        mask[y:y + h, x:x + w] = torch.rand(h, w, generator=generator) > 0.2
    return masks


@pytest.mark.parametrize("size", [(480, 640), (1000, 1333), (37, 50)])
def test_small_masks_are_upsampled_exactly_as_masks_to_size(size):
    small = blob_masks(6, 48, 64)
    expected = Proposals.from_masks(masks_to_size(small, size), torch.arange(6.0))
    proposals = Proposals.from_small_masks(small, torch.arange(6.0), size)
    assert torch.equal(proposals.boxes, expected.boxes) and torch.equal(proposals.scores, expected.scores)
    for index in range(len(expected)):
        assert torch.equal(proposals.regions.full(index), expected.regions.full(index))


@pytest.mark.parametrize("size", [(480, 640), (100, 133), (20, 25)])
def test_crops_with_empty_margins_at_the_image_border_are_upsampled_as_their_full_masks(size):
    small = blob_masks(8, 48, 64, seed=4)
    small[0, :, :] = False
    small[0, 40:, 50:] = True  # in the bottom-right corner
    small[1, :3, :5] = True  # in the top-left corner
    # each crop is its mask's box grown by up to 3 empty rows and columns, clipped to the image
    corners = []
    crops = []
    for index, mask in enumerate(small):
        rows, cols = torch.nonzero(mask.any(dim=1)).flatten(), torch.nonzero(mask.any(dim=0)).flatten()
        top, left = max(0, int(rows[0]) - index % 4), max(0, int(cols[0]) - index % 3)
        crops.append(mask[top:int(rows[-1]) + 1 + index % 2, left:int(cols[-1]) + 1].numpy())
        corners.append((top, left))
    expected = MaskRegions.from_masks(masks_to_size(small, size))
    regions = MaskRegions.from_small_crops(crops, corners, (48, 64), size)
    assert torch.equal(regions.offsets, expected.offsets) and regions.size == size
    for index in range(len(expected)):
        assert torch.equal(regions.full(index), expected.full(index))


def test_a_thin_mask_that_downsampling_skips_is_dropped_as_masks_to_size_drops_it():
    small = torch.zeros(2, 480, 640, dtype=torch.bool)
    small[0, 198:202, 100:300] = True  # rows 198-201: a 72-row output samples rows 196-197 and 202-203
    small[1, 100:300, 100:300] = True
    expected = Proposals.from_masks(masks_to_size(small, (72, 96)), torch.ones(2))
    proposals = Proposals.from_small_masks(small, torch.ones(2), (72, 96))
    assert len(expected) == 1 and len(proposals) == 1
    assert torch.equal(full_masks(proposals.regions), full_masks(expected.regions))


@pytest.mark.slow  # a 48 MP image through the proposal masks: minutes of CPU
def test_proposals_of_a_48_megapixel_image_take_memory_in_proportion_to_their_objects():
    size = (6000, 8000)
    small = blob_masks(200, 480, 640, seed=1)
    proposals = Proposals.from_small_masks(small, torch.ones(200), size)
    assert len(proposals) == 200 and proposals.size == size
    assert torch.equal(proposals.regions.full(7), masks_to_size(small[7:8], size)[0])
    stored = sum(crop.numel() for crop in proposals.regions.crops)
    full = 200 * size[0] * size[1]
    assert stored < full / 20  # the blobs cover a few % of the image each: so do their crops
    x1, y1, x2, y2 = proposals.regions.offsets[0].tolist()
    assert proposals.regions.crops[0].shape == (y2 - y1, x2 - x1)
    kept = filter_proposals(proposals)  # area and box filter on the crops, no full-size mask
    assert 0 < len(kept) <= 200 and kept.size == size


def test_regions_round_trip_full_size_masks_and_their_operations_read_the_crops():
    masks = blob_masks(5, 61, 83)
    masks[2] = False  # an empty mask keeps a 0x0 crop
    regions = MaskRegions.from_masks(masks)
    assert torch.equal(full_masks(regions), masks) and regions.size == (61, 83)
    assert regions.areas().tolist() == masks.flatten(1).sum(1).tolist()
    assert torch.equal(MaskRegions.from_masks(list(masks.numpy()), (61, 83)).offsets, regions.offsets)
    for step in (1, 3, 4):
        assert np.array_equal(regions.grid(step), masks[:, ::step, ::step].numpy())
    truth = masks[0] | masks[1]
    expected = (masks & truth).flatten(1).sum(1) / (masks | truth).flatten(1).sum(1)
    torch.testing.assert_close(regions.ious(truth), expected.double())
    both = MaskRegions.cat([regions.select(torch.tensor([3, 4])), regions.select(torch.tensor([0]))])
    assert torch.equal(full_masks(both), masks[[3, 4, 0]])
    proposals = Proposals.from_masks(masks, torch.arange(5.0))
    assert len(proposals) == 4 and proposals.scores.tolist() == [0.0, 1.0, 3.0, 4.0]  # the empty one dropped
    assert torch.equal(proposals.boxes, boxes_from_masks(masks[[0, 1, 3, 4]]))


class ExhaustedSegmenter:
    def segment(self, image, **context):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:117] DefaultCPUAllocator: not enough memory: you "
                           "tried to allocate 9600000000 bytes.")


def test_an_allocation_failure_names_the_image_and_its_size(tmp_path):
    path = tmp_path / "photo.png"
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(path)
    with pytest.raises(CnosError, match=r"photo\.png: out of memory segmenting this 64x48 image .*DefaultCPUAllocator"):
        segment_images(ExhaustedSegmenter(), [ImageJob(path, 0, 0, "photo")], progress=False)
