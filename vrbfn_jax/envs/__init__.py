"""The paper's five tasks as gymnasium envs, and batched host-side stepping.

``import vrbfn_jax.envs`` registers the ids below with gymnasium. Short names are what the CLI's
``ENV=`` takes.
"""

from __future__ import annotations

import functools

from vrbfn_jax.extras import needed

with needed("envs", __name__):
    import gymnasium as gym

ENV_IDS = {
    "dtc": "vrbfn_jax/DefendTheCenter-v0",
    "hgs": "vrbfn_jax/HealthGatheringSupreme-v0",
    "mwh": "vrbfn_jax/MyWayHome-v0",
    "loc": "vrbfn_jax/Localization-v0",
    "reach": "vrbfn_jax/Reaching-v0",
}

_ENTRY = {
    "dtc": ("vrbfn_jax.envs.doom:DoomEnv", {"scenario": "dtc"}),
    "hgs": ("vrbfn_jax.envs.doom:DoomEnv", {"scenario": "hgs"}),
    "mwh": ("vrbfn_jax.envs.doom:DoomEnv", {"scenario": "mwh"}),
    "loc": ("vrbfn_jax.envs.bullet:LocalizationEnv", {}),
    "reach": ("vrbfn_jax.envs.bullet:ReachingEnv", {}),
}

# Envs whose step waits on a simulator outside the GIL (ViZDoom's engine processes), so that
# threads step several at once. PyBullet computes in-process under the GIL.
THREADED = ("dtc", "hgs", "mwh")

for _short, _id in ENV_IDS.items():
    if _id not in gym.registry:
        _entry, _kwargs = _ENTRY[_short]
        # The time limits live inside the envs (they must report truncated with a real frame).
        gym.register(_id, entry_point=_entry, kwargs=_kwargs, disable_env_checker=True)


def env_id(name: str) -> str:
    """A short name (``hgs``) or a full id -> the registered gymnasium id."""
    if name in ENV_IDS:
        return ENV_IDS[name]
    if name in ENV_IDS.values():
        return name
    raise ValueError(
        f"unknown env {name!r}; allowed: {', '.join(ENV_IDS)} (or {', '.join(ENV_IDS.values())})"
    )


def short_name(name: str) -> str:
    """A short name or a full id -> the short name (``hgs``)."""
    full = env_id(name)
    return next(k for k, v in ENV_IDS.items() if v == full)


def make(name: str, **kwargs) -> gym.Env:
    """``gymnasium.make`` by short name or id, e.g. ``make("hgs", obs_size=128)``."""
    return gym.make(env_id(name), **kwargs)


def spaces(name: str, env_kwargs: dict | None = None) -> tuple[gym.Space, gym.Space]:
    """``(observation space, action space)`` of one env of ``name`` made with ``env_kwargs``.
    It builds one env and closes it, at most once per process for the same arguments."""
    return _spaces(short_name(name), tuple(sorted((env_kwargs or {}).items())))


@functools.cache
def _spaces(name: str, kwargs: tuple) -> tuple[gym.Space, gym.Space]:
    env = make(name, **dict(kwargs))
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()
