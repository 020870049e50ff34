"""Per-env hyperparameters in RL Zoo format (``psmpc.yml``), tuned to run fast on a 2-core CPU."""

from __future__ import annotations

from importlib import resources
from typing import Any

import yaml

__all__ = ["load_hyperparams", "available_envs"]

# Keys of an RL Zoo entry that are not constructor arguments.
_NON_KWARGS = ("n_timesteps", "policy", "n_envs", "normalize", "env_wrapper")


def _read(algo: str) -> dict[str, dict[str, Any]]:
    path = resources.files(__package__).joinpath(f"{algo}.yml")
    if not path.is_file():
        # Only PSMPC's (and MPC's, the same kwargs) are kept here: SAC runs on SB3's defaults (or the RL Zoo's).
        raise ValueError(f"No hyperparameter file for algo {algo!r}: this package holds only 'psmpc' (psmpc.yml)")
    text = path.read_text()
    return yaml.safe_load(text)


def available_envs(algo: str = "psmpc") -> list[str]:
    """Env ids that have a tuned entry."""
    return sorted(_read(algo))


class UnknownEnvError(KeyError):
    """A ``KeyError`` (what a missing key raises) whose message prints as written, not in quotes."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def load_hyperparams(env_id: str, algo: str = "psmpc", with_meta: bool = False) -> dict[str, Any]:
    """Constructor kwargs of ``PSMPC`` for ``env_id`` from ``psmpc.yml``.

    :param env_id: a gymnasium id with an entry in the file
    :param with_meta: also return the RL Zoo keys that are not kwargs (``n_timesteps``, ``policy``)
    """
    table = _read(algo)
    if env_id not in table:
        raise UnknownEnvError(f"No {algo} hyperparameters for {env_id!r}; available: {sorted(table)}")
    entry = dict(table[env_id])
    if with_meta:
        return entry
    return {k: v for k, v in entry.items() if k not in _NON_KWARGS}
