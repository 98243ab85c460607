"""torchvision on CPU torch, for the reference tests.

PyPI's torchvision wheels carry C++ ops built against CUDA torch; beside the CPU build of torch
those ops do not load, and torchvision 0.28's ``_meta_registrations`` then fails at import on
the two ops it registers unguarded (``operator torchvision::nms does not exist``). The models
are pure Python and need none of the ops: declaring those two schemas first lets it import.
"""

from __future__ import annotations


def import_torchvision():
    import torch

    try:
        import torchvision
    except RuntimeError as err:
        if "torchvision::" not in str(err):
            raise
        for op in ("nms", "qnms"):
            torch.library.define(
                f"torchvision::{op}", "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor"
            )
        import sys

        for name in [m for m in sys.modules if m.startswith("torchvision")]:
            del sys.modules[name]
        import torchvision
    return torchvision
