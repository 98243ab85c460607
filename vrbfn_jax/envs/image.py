"""Frame resizing on the host, before frames are batched for the learner."""

from __future__ import annotations

import numpy as np
from PIL import Image


def resize_bilinear(frame: np.ndarray, size: int) -> np.ndarray:
    """uint8[H, W, 3] -> uint8[size, size, 3], bilinear (the paper's choice)."""
    if frame.shape[0] == size and frame.shape[1] == size:
        return frame
    return np.asarray(Image.fromarray(frame).resize((size, size), Image.BILINEAR))
