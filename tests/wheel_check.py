"""The installed wheel as an agent author meets it (``make check-wheel``, run by CI).

Run as ``python tests/wheel_check.py README.md`` from a folder outside the checkout, with the
python of a venv that holds the wheel and its core requirements alone: it runs the README's
"Using the extractor" examples, then a jitted gradient through ``extract.extract``, and checks
that the package came from that venv and brought none of the extras' heavy modules.
"""

import re
import sys
from pathlib import Path

SECTION = "## Using the extractor in your own JAX agent"
# What the core must not import: the extras' simulators, cluster, frameworks and trainer.
HEAVY = ("vizdoom", "pybullet", "ray", "torch", "gymnasium", "cv2", "orbax", "tyro", "rliable")


def examples(readme: str) -> list[str]:
    """The ```python blocks of the README's extractor section, in order."""
    section = readme.split(SECTION, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def main(readme_path: str) -> None:
    blocks = examples(Path(readme_path).read_text())
    assert blocks, f"{readme_path} has no ```python block under {SECTION!r}"
    scope: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"README.md, extractor example {i + 1}", "exec"), scope)

    import jax
    import jax.numpy as jnp

    import vrbfn_jax
    from vrbfn_jax import extract

    where = Path(vrbfn_jax.__file__).resolve()
    assert Path(sys.prefix).resolve() in where.parents, f"vrbfn_jax from {where}, not the venv"
    params = extract.init(jax.random.key(0), num_fields=16, channels=3)
    m = extract.masks(params, 16, 16)
    frames = jax.random.uniform(jax.random.key(1), (2, 16, 16, 3))
    grad = jax.jit(jax.grad(lambda f: extract.extract(params, m, f).sum()))(frames)
    assert grad.shape == frames.shape and bool(jnp.isfinite(grad).all())
    assert float(jnp.abs(grad).sum()) > 0, "the gradient through extract is zero"
    loaded = [name for name in HEAVY if name in sys.modules]
    assert not loaded, f"the core imported {loaded}"
    print(
        f"wheel ok: vrbfn_jax {vrbfn_jax.__version__} from {where.parent}, jax {jax.__version__}, "
        f"{len(blocks)} README examples, jit(grad(extract)) finite and nonzero"
    )


if __name__ == "__main__":
    main(sys.argv[1])
