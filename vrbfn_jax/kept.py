"""A trained agent kept as one file, ``<run>/agent.safetensors``: what acting needs, and no more.

Place in the data flow: a fully trained run's state -> **the kept agent** -> acting (the
evaluation, the studies, the notebook), with ``config.json`` and nothing else from the run: no
critic, no optimiser state, no checkpoint. The file holds, as safetensors tensors named by their
path in the params pytree:

- ``actor/...``: the actor head's Flax params;
- ``trunk/...``: what acting reads of a trainable encoder (``Method.acting_trunk``: CNNauto's
  encoder, not its decoder; the learned fields);
- ``fixed/...``: what the method keeps of its frozen extractor (``Method.keep``: VRBFN's fields,
  whose masks follow from them; CNNrdm's weights; nothing for auto, whose autoencoder is kept
  once in its pretraining cache, which the metadata names).

Its metadata (strings) says whose agent it is (env, method, seed, label), what wrote it (the
record of the command: commit, date, machine), and the train state's counters that acting
reads (``update_step`` drives the continuous actions' scheduled std). The loop key, which the
sampled evaluation draws from, follows from the seed (``agent.keys``).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from vrbfn_jax import agent as A
from vrbfn_jax import config as C
from vrbfn_jax import ppo, record

FILE = "agent.safetensors"
FORMAT = "vrbfn_jax.agent/1"
PARTS = ("actor", "trunk", "fixed")


def _flat(tree: dict) -> dict[str, np.ndarray]:
    flat = traverse_util.flatten_dict(dict(tree), sep="/") if tree else {}
    return {k: np.ascontiguousarray(np.asarray(v)) for k, v in flat.items()}


def _who(cfg: C.TrainConfig) -> dict:
    return {"env": cfg.env, "method": cfg.method, "seed": str(cfg.seed), "label": cfg.label}


def write(
    path: Path,
    plan: C.Plan,
    method: A.Method,
    state: ppo.TrainState,
    fixed,
    stamp: record.Stamp,
) -> Path:
    """Writes ``path/agent.safetensors`` for ``state`` and ``fixed`` (whole or not at all),
    with ``stamp``'s record (the command that wrote it) in its metadata."""
    from safetensors.numpy import save

    arrays, fixed_meta = method.keep(fixed)
    parts = {
        "actor": state.params.actor,
        "trunk": method.acting_trunk(state.params.trunk) if state.params.trunk else {},
        "fixed": arrays,
    }
    tensors = {f"{p}/{k}": v for p in PARTS for k, v in _flat(parts[p]).items()}
    meta = {
        "format": FORMAT,
        **_who(plan.cfg),
        "update_step": str(int(state.update_step)),
        "env_steps": str(int(state.env_steps)),
        "fixed": json.dumps(fixed_meta),
        "record": json.dumps(stamp.finish()),
    }
    out = path / FILE
    record.write_text(out, save(tensors, metadata=meta))
    return out


class KeptError(RuntimeError):
    """An agent file that cannot serve the run it sits in: one line that says why."""


def read(path: Path, plan: C.Plan) -> A.Agent:
    """The agent kept in ``path/agent.safetensors`` for ``plan`` (the run's own config): its
    state holds the actor and the acting trunk, its ``fixed`` the restored extractor."""
    from safetensors import SafetensorError, safe_open

    f = path / FILE
    try:
        with safe_open(str(f), framework="numpy") as st:
            meta = st.metadata() or {}
            tensors = {k: st.get_tensor(k) for k in st.keys()}
    except (OSError, SafetensorError) as err:
        raise KeptError(f"{f} is unreadable ({str(err).strip()[:160]}); restore it") from None
    if meta.get("format") != FORMAT:
        raise KeptError(f"{f} is not an agent file of this project (format {meta.get('format')})")
    want, got = _who(plan.cfg), {k: meta.get(k) for k in _who(plan.cfg)}
    if got != want:
        diffs = ", ".join(f"{k} {got[k]!r} (run: {want[k]!r})" for k in want if got[k] != want[k])
        raise KeptError(f"{f} holds another run's agent: {diffs}")
    nested = traverse_util.unflatten_dict({tuple(k.split("/")): v for k, v in tensors.items()})
    actor, trunk, arrays = (jax.tree.map(jnp.asarray, nested.get(p, {})) for p in PARTS)
    method = A.make_method(plan.cfg)  # draws nothing: the frozen params come from the file
    fixed = method.restore(arrays, json.loads(meta["fixed"]), plan.obs_shape)
    step = lambda k: jnp.asarray(int(meta[k]), jnp.int32)  # noqa: E731
    params = ppo.Params(actor=actor, critic={}, trunk=trunk)
    state = ppo.TrainState(params, (), step("update_step"), step("env_steps"))
    return A.assemble(plan, fixed, state)


def metadata(path: Path) -> dict:
    """The metadata of ``path``'s agent file, its JSON fields decoded (``{}``: no file)."""
    from safetensors import safe_open

    f = path / FILE
    if not f.exists():
        return {}
    with safe_open(str(f), framework="numpy") as st:
        meta = dict(st.metadata() or {})
    return {k: json.loads(v) if k in ("fixed", "record") else v for k, v in meta.items()}
