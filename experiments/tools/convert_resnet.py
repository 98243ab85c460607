"""Convert a torchvision ``resnet18`` state dict (``.pth``) into the ``.safetensors`` file that
``METHOD=resnet`` and ``vrbfn_jax.resnet.load`` read. Needs torch (``pip install torch``).

    python -m experiments.tools.convert_resnet resnet18-f37072fd.pth resnet18.safetensors

The ``.pth`` is torchvision's ImageNet checkpoint (``ResNet18_Weights.IMAGENET1K_V1``), fetched
where you have internet, or any ``torchvision.models.resnet18().state_dict()`` saved with
``torch.save``. Nothing is downloaded here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def convert(src: Path, dst: Path) -> int:
    """Writes ``dst`` from the state dict in ``src``; returns the number of tensors written."""
    import torch
    from safetensors.numpy import save_file

    state = torch.load(src, map_location="cpu", weights_only=True)
    if hasattr(state, "state_dict"):
        state = state.state_dict()
    if not isinstance(state, dict) or "conv1.weight" not in state:
        raise ValueError(f"{src} does not hold a torchvision resnet18 state dict")
    arrays = {
        k: v.detach().cpu().numpy()
        for k, v in state.items()
        if not k.endswith("num_batches_tracked")
    }
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_file(arrays, str(dst), metadata={"source": src.name, "format": "torchvision resnet18"})
    return len(arrays)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path, help="torchvision resnet18 state dict (.pth)")
    ap.add_argument("dst", type=Path, help="output .safetensors")
    args = ap.parse_args(argv)
    try:
        import torch  # noqa: F401
    except ImportError:
        print("error: the converter needs torch: pip install torch", file=sys.stderr)
        return 2
    if not args.src.is_file():
        print(f"error: {args.src}: no such file", file=sys.stderr)
        return 2
    try:
        n = convert(args.src, args.dst)
    except (ValueError, RuntimeError, OSError) as err:
        print(f"error: {err}".splitlines()[0], file=sys.stderr)
        return 2
    print(f"wrote {args.dst} ({n} tensors); use it with --resnet.weights {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
