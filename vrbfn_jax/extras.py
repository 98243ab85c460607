"""Which of pyproject.toml's extras brings an optional dependency, said when one is missing.

``pip install vrbfn_jax`` is the core: the extractor, the learner and their networks (jax, flax,
optax, numpy, safetensors). A module that needs more imports it under :func:`needed`, so that a
missing package is one line that names the extra to install, not a bare ``No module named``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


class MissingExtra(ModuleNotFoundError):
    """An optional dependency is not installed; the message names the extra that brings it."""


@contextlib.contextmanager
def needed(extra: str, module: str) -> Iterator[None]:
    """Imports under this block that fail say that ``module`` needs the ``extra`` extra::

    with extras.needed("envs", __name__):
        import vizdoom
    """
    try:
        yield
    except ModuleNotFoundError as err:
        if isinstance(err, MissingExtra):
            raise
        raise MissingExtra(
            f"{module} needs {err.name or 'a package'}, which the [{extra}] extra brings: "
            f"pip install 'vrbfn_jax[{extra}]' (in a checkout, make install brings every extra)",
            name=err.name,
        ) from None
