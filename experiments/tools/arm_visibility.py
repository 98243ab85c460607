"""In how many of auto's reach pretraining frames is the arm visible? By PyBullet's mask.

The paper explains Auto's failure on reach by the arm being rarely in view while the frames of
random actions are gathered. This replays ``pretrain.gather_frames`` exactly as auto's
pretraining calls it (its seed, frame skip and envs; in this process, which the frames do not
depend on), and for each kept frame renders the physics client's segmentation mask from the
frame's own camera: the frame shows the arm if any pixel belongs to the Kuka body. The first
``--frames`` are the pretraining set's first ones (a prefix of the same stream). Writes
``results/arm_visibility.json``.

    python -m experiments.tools.arm_visibility [--frames 20000]
"""

from __future__ import annotations

import argparse

import numpy as np
import pybullet as pb

from experiments.bench.common import write_result
from experiments.train import parse
from vrbfn_jax import config as C
from vrbfn_jax import pretrain
from vrbfn_jax.envs.bullet import SCENE


def arm_pixels(u) -> int:
    """Pixels of the reach env ``u``'s current frame that show the arm, by segmentation."""
    eye = u._cube_pos + np.array(SCENE["reach_eye_offset"])
    view = pb.computeViewMatrix(eye, u._cube_pos, [0, 0, 1])
    _, _, _, _, seg = pb.getCameraImage(
        u.obs_size,
        u.obs_size,
        view,
        u._proj,
        shadow=0,
        renderer=pb.ER_TINY_RENDERER,
        physicsClientId=u._client,
    )
    return int(np.count_nonzero(np.asarray(seg) == u._kuka))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20_000)
    args = ap.parse_args(argv)
    plan = C.resolve(parse(["--env", "reach", "--method", "auto"]))
    cfg, a = plan.cfg, plan.cfg.auto
    pixels: list[int] = []

    def look(v, envs):
        pixels.extend(arm_pixels(v._block.envs[i].unwrapped) for i in envs)

    pretrain.gather_frames(
        cfg.env,
        pretrain.gather_kwargs(plan),
        args.frames,
        a.max_skip,
        a.seed,
        cfg.num_envs,
        num_workers=0,
        on_kept=look,
    )
    px = np.asarray(pixels)
    body = {
        "env": "reach",
        "frames": len(px),
        "of_pretraining_frames": a.frames,
        "auto": {"seed": a.seed, "max_skip": a.max_skip, "num_envs": cfg.num_envs},
        "share_with_arm": float(np.mean(px > 0)),
        "arm_pixels_mean_when_visible": float(px[px > 0].mean()) if (px > 0).any() else 0.0,
        "frame_pixels": cfg.obs_size**2,
    }
    command = f"python -m experiments.tools.arm_visibility --frames {args.frames}"
    path = write_result("arm_visibility", body, command)
    print(
        f"reach: the arm is visible in {body['share_with_arm']:.1%} of the first {len(px):,} of "
        f"auto's {a.frames:,} pretraining frames (segmentation mask); wrote {path}"
    )


if __name__ == "__main__":
    main()
