"""Callbacks for PSMPC runs."""

from __future__ import annotations

import copy
import warnings
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, sync_envs_normalization

__all__ = ["ActorEvalCallback"]


class ActorEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` that also evaluates the distilled actor of a ``PSMPC(distill=True)`` model.

    At each evaluation the actor alone (``model.actor``) plays the same number of episodes on the eval env, with the
    callback's ``deterministic`` setting; its mean return is logged as ``eval/actor_mean_reward`` beside SB3's
    ``eval/mean_reward`` (the planner's, or whatever ``model.act_with`` selects) and kept in :attr:`actor_results`.

    Takes the arguments of :class:`~stable_baselines3.common.callbacks.EvalCallback`.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.actor_results: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        model: Any = self.model  # a PSMPC (act_with, actor); SB3 types it as BaseAlgorithm
        if getattr(model, "actor", None) is not None and self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            if model.get_vec_normalize_env() is not None:
                # What the parent does before its own evaluation: the eval env normalises with the training stats.
                sync_envs_normalization(self.training_env, self.eval_env)
            # The actor plays first; the eval env is then put back as it was, so that SB3's evaluation of the planner
            # starts from the same states as the actor's, and scores what a plain EvalCallback would.
            snapshot = _reset_state(self.eval_env)
            mean = self._actor_mean_return(model)
            _restore_reset_state(self.eval_env, snapshot)
            self.actor_results.append((self.num_timesteps, mean))
            # Recorded before the parent's evaluation, whose logger.dump() then writes both.
            self.logger.record("eval/actor_mean_reward", mean)
        return super()._on_step()

    def _actor_mean_return(self, model: Any) -> float:
        def evaluate(policy: Any) -> float:
            returns, _ = evaluate_policy(
                policy,
                self.eval_env,
                n_eval_episodes=self.n_eval_episodes,
                deterministic=self.deterministic,
                return_episode_rewards=True,
                warn=self.warn,
            )
            return float(np.mean(returns))

        if not hasattr(model, "act_with"):
            return evaluate(model.actor)  # any other model with an actor (SB3's SAC), as before
        # A PSMPC is evaluated through its own predict, which un-normalises a VecNormalize-d observation before the
        # actor sees it.
        acting_with, model.act_with = model.act_with, "actor"
        try:
            return evaluate(model)
        finally:
            model.act_with = acting_with


def _reset_state(env: VecEnv) -> tuple[list[Any], list[Any], list[Any]] | None:
    """What decides the eval env's next start states: each env's RNG and the seeds and options waiting for its next
    reset. ``None`` (with a warning) where the VecEnv does not expose them."""
    base = env.unwrapped
    try:
        generators = copy.deepcopy(env.get_attr("np_random"))
        return generators, list(base._seeds), list(base._options)  # type: ignore[attr-defined]
    except (AttributeError, TypeError) as error:
        warnings.warn(
            f"ActorEvalCallback cannot save the eval env's RNG ({error}): the planner is evaluated from other start states "
            "than the actor",
            stacklevel=3,
        )
        return None


def _restore_reset_state(env: VecEnv, state: tuple[list[Any], list[Any], list[Any]] | None) -> None:
    if state is None:
        return
    generators, seeds, options = state
    base = env.unwrapped
    for index, generator in enumerate(generators):
        env.set_attr("np_random", generator, indices=[index])
    base._seeds, base._options = seeds, options  # type: ignore[attr-defined]
