"""Frame resizing on the host, before frames are batched for the learner."""

from __future__ import annotations

import numpy as np

from vrbfn_jax.extras import needed

with needed("envs", __name__):
    import cv2

# The envs step in worker processes, one per core: OpenCV's own thread pool would only contend.
cv2.setNumThreads(1)


def resize_bilinear(frame: np.ndarray, size: int) -> np.ndarray:
    """uint8[H, W, 3] -> uint8[size, size, 3] by bilinear interpolation (the paper's choice).

    OpenCV's INTER_LINEAR: each output pixel interpolates its 4 nearest source pixels (no
    antialiasing prefilter), about 10 us a frame here, against about 180 us for PIL's
    antialiased bilinear. On a 2-core machine the simulator shares the CPU with this work, so
    it shows in the env's steps/s almost one to one.
    """
    if frame.shape[0] == size and frame.shape[1] == size:
        return frame
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_LINEAR)
