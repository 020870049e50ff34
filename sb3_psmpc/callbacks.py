"""Callbacks for PSMPC runs."""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import sync_envs_normalization

__all__ = ["ActorEvalCallback"]


class ActorEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` that also evaluates the distilled actor of a ``PSMPC(distill=True)`` model.

    At each evaluation the actor alone (``model.actor``) plays the same number of deterministic episodes on the
    eval env; its mean return is logged as ``eval/actor_mean_reward`` beside SB3's ``eval/mean_reward`` (the
    planner's, or whatever ``model.act_with`` selects) and kept in :attr:`actor_results`.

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
            mean = self._actor_mean_return(model)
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
