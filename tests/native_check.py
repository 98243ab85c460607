"""experiments/jax_native.py's check (``make check-native``, CI), in its own venv.

A few updates of each encoder on Breakout, two seeds under one vmap: the same seeds give the
same params, metrics and test returns bit for bit; a run stopped after its first chunk and
resumed from its checkpoint ends where the unbroken one did; render paints what MinAtar holds;
a bad setting is one line. Run as ``.venv-native/bin/python tests/native_check.py``.
"""

import dataclasses
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import jax_native as N  # noqa: E402

TINY = dict(num_envs=4, rollout=8, steps=4 * 4 * 8, chunk=2, seeds=2, test_episodes=2)


def _params(path: Path) -> list[np.ndarray]:
    with np.load(path / "checkpoint.npz") as f:
        return [f[k] for k in sorted(f.files, key=lambda k: int(k.split("_")[1]))]


def _run(cfg: N.Config, stop_after: int | None = None) -> tuple[dict, list[np.ndarray]]:
    """Trains ``cfg``; with ``stop_after``, only that many updates first (then the caller
    resumes). Returns the result (or the checkpoint's rows) and the runner's leaves."""
    if stop_after is not None:  # as the host loop leaves a run stopped after its first chunks
        agent = N.make_agent(cfg)
        runner = N.init_seeds(agent, N.seed_keys(cfg))
        runner, metrics = N.compiled_chunk(agent, stop_after)(runner)
        cfg.path.mkdir(parents=True, exist_ok=True)
        N._save(cfg.path, runner, N.rows_of(cfg, jax.device_get(metrics), 0, stop_after), cfg)
    result = N.train(cfg, log=lambda _: None)
    return result, _params(cfg.path)


def check_render() -> None:
    obs = jnp.zeros((10, 10, 4)).at[9, 3, 0].set(1).at[2, 2, 3].set(1).at[2, 2, 1].set(1)
    frame = N.render(obs, N.palette("breakout"))
    assert frame.shape == (64, 64, 3) and frame.dtype == jnp.uint8
    # Cell (9, 3) is rows 58..63, columns 19..25 at 64 / 10 pixels a cell: the paddle, white.
    assert tuple(frame[60, 20]) == N.RGB["white"], frame[60, 20]
    assert tuple(frame[13, 13]) == N.RGB["red"]  # the later channel (brick) over the ball
    assert tuple(frame[0, 0]) == (0, 0, 0)


def check_repeats_and_resumes(encoder: str, out: Path) -> None:
    a = N.Config(encoder=encoder, out=str(out / "a"), **TINY)
    b = dataclasses.replace(a, out=str(out / "b"))
    c = dataclasses.replace(a, out=str(out / "c"))
    ra, pa = _run(a)
    for other, stop in ((b, None), (c, 2)):
        ro, po = _run(other, stop_after=stop)
        what = "a resumed run" if stop else "a second run"
        assert ra["test"] == ro["test"], (what, ra["test"], ro["test"])
        assert len(pa) == len(po), what
        assert all(np.array_equal(x, y) for x, y in zip(pa, po, strict=True)), what
        assert (a.path / "metrics.csv").read_text() == (other.path / "metrics.csv").read_text()
    print(f"{encoder}: a second run and a resumed one agree bit for bit ({ra['test']['per_seed']})")


def check_bad_input() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "jax_native.py"), "--game", "pong"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and out.stderr.strip().splitlines() == [
        "error: unknown game 'pong'; allowed: breakout, space_invaders, asterix, freeway"
    ], out.stderr


def main() -> None:
    check_render()
    check_bad_input()
    with tempfile.TemporaryDirectory() as tmp:
        for encoder in N.ENCODERS:
            check_repeats_and_resumes(encoder, Path(tmp) / encoder)
    print(f"native ok: jax {jax.__version__}, on {jax.devices()[0]}")


if __name__ == "__main__":
    main()
