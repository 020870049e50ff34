"""The data sets of Algorithm 2: the transitions the ensemble is fitted on (``D``), and the planner-labelled
states the actor is distilled from (``D'``).

An SB3 :class:`~stable_baselines3.common.buffers.ReplayBuffer`, so ``save_replay_buffer``/``load_replay_buffer``
and ``CheckpointCallback(save_replay_buffer=True)`` work as for SAC, and carry both data sets in one file. It
holds raw (unnormalised) observations; ``timeouts`` mark truncations so that only real terminations count as
terminal.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer

__all__ = ["LabelChunk", "TransitionBuffer", "Transitions"]


class Transitions(NamedTuple):
    """Flat arrays of every stored transition, oldest first within each env.

    ``holdout_keys``: one number in [0, 1) per transition, fixed for as long as it is stored (a function of its
    slot), which the model's fit splits holdout from training rows by (``ProbabilisticEnsemble.fit``).
    """

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    holdout_keys: np.ndarray | None = None

    def select(self, keep: np.ndarray) -> Transitions:
        """The transitions where ``keep`` (a boolean or index array over them) says."""
        return Transitions(*(None if field is None else field[keep] for field in self))  # type: ignore[arg-type]


#: Weyl-sequence step (the golden ratio's fractional part): slot k's key frac((k + 1) * step) spreads any run of
#: consecutive slots evenly over [0, 1), so about the holdout ratio of every episode is held out, with no RNG drawn.
_KEY_STEP = (math.sqrt(5.0) - 1.0) / 2.0


def slot_holdout_keys(buffer_size: int, n_envs: int) -> np.ndarray:
    """``(buffer_size, n_envs)`` keys in [0, 1), one per slot of a ring buffer (see :class:`Transitions`)."""
    slots = np.arange(buffer_size, dtype=np.float64)[:, None] * n_envs + np.arange(n_envs, dtype=np.float64) + 1.0
    return np.mod(slots * _KEY_STEP, 1.0)


class LabelChunk(NamedTuple):
    """States of ``D'`` with the planner's actions there, made before actor fit number ``made_at``; ``final``: by
    the final planner (``PSMPC.relabel_with_final_planner``), what ``refit_actor("final")`` fits on."""

    made_at: int
    states: np.ndarray
    labels: np.ndarray
    final: bool = False  # chunks pickled before this field existed read as not final


class TransitionBuffer(ReplayBuffer):
    """Replay buffer of raw transitions with whole-buffer access for model fitting, and the distillation data.

    Takes the arguments of :class:`~stable_baselines3.common.buffers.ReplayBuffer`; timeouts are always
    tracked (``handle_timeout_termination=True``) so that :attr:`Transitions.terminated` excludes truncations.

    :attr:`label_chunks` (the labelled data set ``D'``) and :attr:`actor_states` (states the actor visited since
    its last fit, waiting for labels) live here, not on the algorithm, so that a saved replay buffer resumes
    distillation with every label it had.
    """

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        kwargs.setdefault("handle_timeout_termination", True)
        kwargs.setdefault("optimize_memory_usage", False)
        if kwargs["optimize_memory_usage"]:
            raise ValueError("TransitionBuffer needs next observations stored: optimize_memory_usage must be False")
        if not kwargs["handle_timeout_termination"]:
            raise ValueError("TransitionBuffer tracks timeouts to tell truncations from terminations: it cannot be turned off")
        super().__init__(*args, **kwargs)
        self.label_chunks: list[LabelChunk] = []
        self.actor_states: list[np.ndarray] = []
        #: ``(buffer_size, n_envs)``: transitions stored for the row layout but left out of the model's data (their
        #: next state is unknown, e.g. a terminal observation that VecNormalize clipped)
        self.lost = np.zeros((self.buffer_size, self.n_envs), dtype=bool)

    def __setstate__(self, state: dict) -> None:
        # A buffer pickled before the distillation data moved here has none, nor lost transitions.
        state.setdefault("label_chunks", [])
        state.setdefault("actor_states", [])
        state.setdefault("lost", np.zeros((state["buffer_size"], state["n_envs"]), dtype=bool))
        self.__dict__.update(state)

    def add(  # type: ignore[override]
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        lost: np.ndarray | None = None,
    ) -> None:
        """SB3's ``add`` of one row (one transition per env); ``lost`` marks the envs whose transition the model must
        not be fitted on."""
        self.lost[self.pos] = False if lost is None else lost  # the row super().add fills, before pos moves on
        super().add(obs, next_obs, action, reward, done, infos)

    def close_episodes(self) -> None:
        """End every env's stored episode at its newest row, as a truncation (``dones`` and ``timeouts`` set): the env
        was reset under a running episode (a new ``learn``), so the next row starts another one. The transition
        itself stays non-terminal; a row that already ends an episode is left as it is."""
        if self.size() == 0:
            return
        newest = (self.pos - 1) % self.buffer_size
        running = self.dones[newest] < 0.5
        self.timeouts[newest, running] = 1.0
        self.dones[newest, running] = 1.0

    def num_transitions(self) -> int:
        """Transitions the model can be fitted on (lost ones excluded)."""
        return self.size() * self.n_envs - int(self.lost[: self.size()].sum())

    def _rows_oldest_first(self) -> np.ndarray:
        """Indices of the stored rows in time order: a full ring buffer's oldest row is at ``pos``."""
        if self.full:
            return np.concatenate([np.arange(self.pos, self.buffer_size), np.arange(0, self.pos)])
        return np.arange(self.size())

    def all_transitions(self) -> Transitions:
        """Every stored transition, flattened over envs (``(N, dim)`` arrays)."""
        n = self.size()
        if n == 0:
            raise ValueError("The buffer is empty: collect transitions before fitting the model")
        order = self._rows_oldest_first()

        def flat(array: np.ndarray) -> np.ndarray:
            picked = array[order]
            return picked.swapaxes(0, 1).reshape(n * self.n_envs, *picked.shape[2:])

        obs = flat(self.observations).reshape(n * self.n_envs, -1).astype(np.float32)
        next_obs = flat(self.next_observations).reshape(n * self.n_envs, -1).astype(np.float32)
        actions = flat(self.actions).reshape(n * self.n_envs, -1).astype(np.float32)
        rewards = flat(self.rewards).reshape(-1).astype(np.float32)
        dones = flat(self.dones).reshape(-1)
        timeouts = flat(self.timeouts).reshape(-1)
        terminated = (dones > 0.5) & ~(timeouts > 0.5)
        kept = ~flat(self.lost).reshape(-1)
        if not kept.any():
            raise ValueError("Every stored transition is marked lost: collect transitions before fitting the model")
        keys = flat(slot_holdout_keys(self.buffer_size, self.n_envs)).reshape(-1)
        return Transitions(obs[kept], actions[kept], next_obs[kept], rewards[kept], terminated[kept], keys[kept])

    def recent_episodes(self, max_states: int) -> list[np.ndarray]:
        """The observations of the most recent episodes, oldest first, each ``(T_i, obs_dim)`` in time order, with at
        most ``max_states`` in all: whole episodes from the newest back, and of the one that passes the cap, its last
        states. An episode still running (no done yet) counts, and so does the remainder of one whose start the
        ring buffer has overwritten. An empty buffer has none.

        :param max_states: states to return at most (>= 1)
        """
        if max_states < 1:
            raise ValueError(f"max_states must be >= 1, got {max_states}")
        n = self.size()
        if n == 0:
            return []
        order = self._rows_oldest_first()
        pieces: list[tuple[int, np.ndarray]] = []  # (buffer age of the episode's last row, its observations)
        for env in range(self.n_envs):
            obs = self.observations[order, env].reshape(n, -1)
            ends = np.flatnonzero(self.dones[order, env] > 0.5) + 1  # a done row closes its episode
            starts = np.concatenate([[0], ends])
            stops = np.concatenate([ends, [n]])
            pieces.extend((int(stop), obs[start:stop]) for start, stop in zip(starts, stops) if stop > start)
        pieces.sort(key=lambda piece: piece[0])
        episodes: list[np.ndarray] = []
        left = max_states
        for _, episode in reversed(pieces):
            if left <= 0:
                break
            episodes.append(episode[-left:].astype(np.float32))
            left -= len(episodes[-1])
        return episodes[::-1]

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` observations drawn uniformly from the buffer, e.g. for labelling by the planner."""
        upper = self.size()
        rows = rng.integers(0, upper, size=n)
        envs = rng.integers(0, self.n_envs, size=n)
        return self.observations[rows, envs].reshape(n, -1).astype(np.float32)
