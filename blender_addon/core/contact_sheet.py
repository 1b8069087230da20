"""One image of all views of an object, because people check templates by eye."""

import math

import numpy as np

MAX_SHEET_WIDTH = 2048


def contact_sheet(images: list[np.ndarray], thumb: int = 128) -> np.ndarray:
    """Tile uint8 HxWx3 views row by row (ceil(sqrt(N)) columns), each shrunk by an integer block mean."""
    columns = math.ceil(math.sqrt(len(images)))
    rows = math.ceil(len(images) / columns)
    height, width = images[0].shape[:2]
    factor = max(1, math.ceil(max(height, width) / min(thumb, MAX_SHEET_WIDTH // columns)))
    th, tw = height // factor, width // factor
    sheet = np.zeros((rows * th, columns * tw, 3), np.uint8)
    for index, image in enumerate(images):
        small = image[:th * factor, :tw * factor].reshape(th, factor, tw, factor, 3).mean(axis=(1, 3))
        row, column = divmod(index, columns)
        sheet[row * th:(row + 1) * th, column * tw:(column + 1) * tw] = np.round(small).astype(np.uint8)
    return sheet
