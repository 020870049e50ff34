"""PSMPC/MPC through SB3's machinery: learn, callbacks, predict state, save/load, VecEnvs."""

from __future__ import annotations

import os
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import PointEnv, point_reward
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback, LogEveryNTimesteps
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_psmpc import MPC, PSMPC, load_hyperparams
from sb3_psmpc.planning import ICEMOptimizer


class CaptureLog(KVWriter):
    """Keeps every logger dump (key -> value) in memory."""

    def __init__(self) -> None:
        self.dumps: list[dict] = []

    def write(self, key_values, key_excluded, step=0) -> None:
        self.dumps.append(dict(key_values))


class HookRecorder(BaseCallback):
    def __init__(self, stop_at: int | None = None) -> None:
        super().__init__()
        self.calls: dict[str, int] = {}
        self.stop_at = stop_at

    def _hit(self, name: str) -> None:
        self.calls[name] = self.calls.get(name, 0) + 1

    def _on_training_start(self) -> None:
        self._hit("training_start")

    def _on_rollout_start(self) -> None:
        self._hit("rollout_start")

    def _on_step(self) -> bool:
        self._hit("step")
        return self.stop_at is None or self.n_calls < self.stop_at

    def _on_rollout_end(self) -> None:
        self._hit("rollout_end")

    def _on_training_end(self) -> None:
        self._hit("training_end")


def test_envs_used_pass_checkers() -> None:
    check_env(PointEnv())
    for env_id in ("Pendulum-v1", "InvertedPendulum-v5"):
        check_env(gym.make(env_id).unwrapped)


def test_learn_pendulum_smoke_logs_and_hooks(tiny_kwargs, tmp_path) -> None:
    hooks = HookRecorder()
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, tensorboard_log=str(tmp_path), **tiny_kwargs)
    model.learn(450, callback=hooks, progress_bar=True)
    assert model.num_timesteps == 450
    assert hooks.calls["step"] == 450
    for hook in ("training_start", "rollout_start", "rollout_end", "training_end"):
        assert hooks.calls.get(hook, 0) >= 1, hook
    # learning_starts=50 then a refit after each of the episodes that ended at 200 and 400 steps.
    assert model._n_updates == 3
    assert model.replay_buffer.num_transitions() == 450
    events = [f for _, _, files in os.walk(tmp_path) for f in files if f.startswith("events.out.tfevents")]
    assert events, "TensorBoard events were written"


def test_each_refit_logs_the_model_fit(tiny_kwargs) -> None:
    capture = CaptureLog()
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(450)
    fits = [values for values in capture.dumps if "train/holdout_mse" in values]
    # Fits at steps 50, 200 and 400, each written in its own row (the third was lost when dumps came only at
    # episode ends, as in SB3's off-policy algorithms: the next one came after this budget).
    assert model._n_updates == 3 and len(fits) == 3
    for values in fits:
        assert 0 <= values["train/members_improved"] <= model.ensemble_size
        assert values["train/model_epochs"] <= model.model_epochs and np.isfinite(values["train/holdout_nll"])
    # The first fit starts from random weights: every member improves on them.
    assert fits[0]["train/members_improved"] == model.ensemble_size
    assert any("rollout/ep_rew_mean" in values for values in capture.dumps)


def spinning_forward(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """Pendulum transitions that start with a positive angular velocity (a fit filter for the test below)."""
    return obs[:, 2] > 0


def test_fit_filter_fits_only_the_transitions_it_keeps_and_survives_save_load(tiny_kwargs, tmp_path) -> None:
    capture = CaptureLog()
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, fit_filter=spinning_forward, **tiny_kwargs)
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(400)
    stored = model.replay_buffer.all_transitions()
    kept = int((stored.obs[:, 2] > 0).sum())
    assert 0 < kept < len(stored.obs)
    fit = [values for values in capture.dumps if "train/n_transitions" in values][-1]
    assert fit["train/n_transitions"] == kept and fit["train/n_filtered_out"] == len(stored.obs) - kept
    # The input normaliser is fitted on what the model trains on: only positive angular velocities.
    assert model.policy.ensemble.input_mean[0, 2] > 0.5
    model.save(tmp_path / "filtered")
    loaded = PSMPC.load(tmp_path / "filtered")
    assert loaded.fit_filter(stored.obs, stored.actions, stored.next_obs).sum() == kept
    named = PSMPC("MlpPolicy", "InvertedPendulum-v5", fit_filter="inverted_pendulum_off_rail", **tiny_kwargs)
    named.save(tmp_path / "named")
    assert PSMPC.load(tmp_path / "named").fit_filter == "inverted_pendulum_off_rail"


def test_terminal_cost_is_re_solved_after_every_refit_and_survives_save_load(tiny_kwargs, tmp_path) -> None:
    capture = CaptureLog()
    model = PSMPC("MlpPolicy", "InvertedPendulum-v5", seed=0, terminal_cost="inverted_pendulum_lqr", **tiny_kwargs)
    # Not `... is cost`: mypy would narrow cost to None (it sees no overlap of LQRTerminalCost and StateCostFn).
    assert model.policy.evaluator.terminal_cost is model.policy.terminal_cost
    cost = model.policy.terminal_cost
    assert cost is not None
    untrained = cost.cost_matrix.clone()  # the state cost itself until a fit
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(300)
    fits = [values for values in capture.dumps if "train/terminal_cost_solved" in values]
    assert model._n_updates >= 2 and fits and fits[-1]["train/terminal_cost_solved"] == 1.0
    # P is the Riccati solution of the final model's linearisation, not the untrained diagonal.
    solved = cost.cost_matrix.clone()
    assert not th.allclose(solved, untrained)
    cost.fit(model.policy.ensemble)
    th.testing.assert_close(cost.cost_matrix, solved)
    model.save(tmp_path / "lqr")
    loaded = PSMPC.load(tmp_path / "lqr")
    assert loaded.terminal_cost == "inverted_pendulum_lqr"
    loaded_cost = loaded.policy.terminal_cost
    assert loaded_cost is not None
    assert th.equal(loaded_cost.cost_matrix, solved) and bool(loaded_cost.solved)
    assert model.env is not None
    obs = model.env.reset()
    assert isinstance(obs, np.ndarray)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    # It holds no trained weights, so load can drop a file's terminal cost, or add one to a file saved without.
    without = PSMPC.load(tmp_path / "lqr", terminal_cost=None)
    assert without.policy.terminal_cost is None and without.policy.evaluator.terminal_cost is None
    without.predict(obs, deterministic=True)
    without.save(tmp_path / "none")
    added = PSMPC.load(tmp_path / "none", terminal_cost="inverted_pendulum_lqr")
    added_cost = added.policy.terminal_cost
    assert added_cost is not None
    th.testing.assert_close(added_cost.cost_matrix, solved)  # solved on the loaded ensemble
    assert bool(added_cost.solved)
    assert np.array_equal(added.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_load_with_another_terminal_cost_plans_with_that_cost_not_the_files(tiny_kwargs, tmp_path) -> None:
    saved_spec = dict(state_cost=[1.0, 1.0, 0.1], action_cost=0.1, weight=0.3, set_point_obs=[1.0, 0.0, 0.0])
    new_spec = dict(state_cost=[1.0, 1.0, 0.1], action_cost=0.1, weight=3.0, set_point_obs=[-1.0, 0.0, 0.0])
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, terminal_cost=saved_spec, **tiny_kwargs)
    model.learn(250)
    model.save(tmp_path / "cost")
    loaded = PSMPC.load(tmp_path / "cost", terminal_cost=new_spec)
    # What a model built with the new spec and given the file's weights plans with.
    built = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, terminal_cost=new_spec, **tiny_kwargs)
    built.policy.ensemble.load_state_dict(model.policy.ensemble.state_dict())
    assert built.policy.fit_terminal_cost()
    cost, expected = loaded.policy.terminal_cost, built.policy.terminal_cost
    assert cost is not None and expected is not None
    assert cost.set_point.tolist() == [-1.0, 0.0, 0.0]  # the file's [1, 0, 0] before the fix
    th.testing.assert_close(cost.cost_matrix, expected.cost_matrix)
    assert bool(cost.solved)


def test_setting_the_actors_weights_alone_leaves_the_fitted_model_as_it_is(tiny_kwargs) -> None:
    kwargs = {**tiny_kwargs, "distill": True, "actor_epochs": 2, "label_states_per_iter": 10, "relabel": "member"}
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    model.learn(250)
    ensemble = model.policy.ensemble
    before = {key: value.clone() for key, value in ensemble.state_dict().items()}
    assert not th.equal(before["target_std"], th.ones_like(before["target_std"]))
    actor_only = {key: value for key, value in model.get_parameters()["policy"].items() if key.startswith("actor.")}
    model.set_parameters({"policy": actor_only}, exact_match=False)
    for key, value in ensemble.state_dict().items():
        assert th.equal(value, before[key]), key  # target_std, target_mean, learns_variance were reset to 0 / 1 / True
    # The input normaliser alone: the fill-in for saves older than the target normaliser reset it too.
    input_only = {"ensemble.input_mean": before["input_mean"], "ensemble.input_std": before["input_std"]}
    model.set_parameters({"policy": input_only}, exact_match=False)
    for key, value in ensemble.state_dict().items():
        assert th.equal(value, before[key]), key


def test_the_fit_that_ends_learn_is_logged_with_its_timestep(tiny_kwargs) -> None:
    capture = CaptureLog()
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(400)  # the budget ends with an episode: learn fits on it before returning
    fits = [values for values in capture.dumps if "train/holdout_mse" in values]
    assert model._n_updates == 3 and len(fits) == 3
    # Each fit in its own row at its own step: the first at learning_starts, then after each episode (with that
    # episode's row). A CSV or JSON reader places each row by its time/total_timesteps.
    assert [values.get("time/total_timesteps") for values in fits] == [50, 200, 400]
    assert [values["train/n_transitions"] for values in fits] == [50, 200, 400]
    assert "rollout/ep_rew_mean" in fits[1] and "rollout/ep_rew_mean" in fits[2]
    assert len([values for values in capture.dumps if values.get("time/total_timesteps") == 200]) == 1


def test_the_last_refit_of_a_learn_that_ends_mid_episode_is_logged(tiny_kwargs) -> None:
    capture = CaptureLog()
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(250)  # fits at 50 and 200; it ends 50 steps into the second episode
    assert model._n_updates == 2
    fits = [values for values in capture.dumps if "train/n_transitions" in values]
    assert [values["train/n_transitions"] for values in fits] == [50, 200]  # the old code wrote only the first


def test_log_every_n_timesteps_writes_a_row_every_n_steps(tiny_kwargs) -> None:
    # SB3's LogEveryNTimesteps calls model.dump_logs(): the base class's raised NotImplementedError.
    capture = CaptureLog()
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(150, callback=LogEveryNTimesteps(n_steps=25), log_interval=None)
    steps = [values.get("time/total_timesteps") for values in capture.dumps]
    assert [step for step in steps if step is not None and step % 25 == 0] == [25, 50, 75, 100, 125, 150]


def test_on_step_false_stops_training(tiny_kwargs) -> None:
    hooks = HookRecorder(stop_at=30)
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(1000, callback=hooks)
    assert model.num_timesteps == 30
    assert hooks.calls["training_end"] == 1


def test_a_learn_stopped_by_a_callback_keeps_its_last_transition_and_resumes_from_the_env_state(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(1000, callback=HookRecorder(stop_at=120))
    assert model.replay_buffer.size() == 120  # the step the callback stopped at is stored, not lost
    model.learn(30, reset_num_timesteps=False)
    data = model.replay_buffer.all_transitions()
    assert len(data.obs) == 150  # within the first Pendulum episode (200 steps)
    # Each transition starts where the last one ended: resuming did not store one from a stale observation.
    np.testing.assert_array_equal(data.obs[1:], data.next_obs[:-1])


def test_a_model_saved_as_a_refit_fell_due_resumes_without_its_buffer(tiny_kwargs, tmp_path) -> None:
    """SB3's StopTrainingOnMaxEpisodes stops learn on an episode's last step, so the file is saved with a refit
    due; loaded without its replay buffer, the model plans on for an iteration and then refits on the new data."""
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    kwargs = {**tiny_kwargs, "learning_starts": 30}
    model = PSMPC("MlpPolicy", PointEnv(max_steps=40), seed=0, reward_fn=point_reward, **kwargs)
    model.learn(10_000, callback=StopTrainingOnMaxEpisodes(max_episodes=2))
    assert model.num_timesteps == 80 and model._refit_due()
    model.save(tmp_path / "m.zip")
    loaded = PSMPC.load(tmp_path / "m.zip", env=PointEnv(max_steps=40), custom_objects={"reward_fn": point_reward})
    fits = loaded._n_updates
    with pytest.warns(UserWarning, match="replay buffer is empty but the model is fitted"):
        loaded.learn(39, reset_num_timesteps=False)  # within the first resumed episode: no refit yet
    assert loaded.num_timesteps == 119 and loaded._n_updates == fits
    loaded.learn(1, reset_num_timesteps=False)  # that episode's last step: the refit, on its 40 transitions
    assert loaded._n_updates > fits and loaded.replay_buffer.num_transitions() == 40


def test_an_episode_cut_by_a_new_learns_env_reset_ends_there_in_the_buffer(tiny_kwargs) -> None:
    """learn() with reset_num_timesteps=True (SB3's default) resets the env under a running episode; the buffer
    kept no boundary there, so recent_episodes (the final relabelling's states) joined the two episodes."""
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)  # 200-step episodes
    model.learn(6)
    model.learn(4)
    episodes = model.replay_buffer.recent_episodes(100)
    assert [len(episode) for episode in episodes] == [6, 4]
    data = model.replay_buffer.all_transitions()
    assert not data.terminated.any()  # cut, not terminated: the model still learns those transitions as non-terminal
    model.learn(5, reset_num_timesteps=False)  # no reset: the episode goes on
    assert [len(episode) for episode in model.replay_buffer.recent_episodes(100)] == [6, 9]


def test_the_episode_a_new_learns_reset_starts_gets_its_own_member_and_plan(tiny_kwargs) -> None:
    """After that reset a random phase (learning_starts) overwrote episode_start, so the first plan of the new
    episode carried the cut episode's Thompson member and warm-start plan into it."""
    model = PSMPC(
        "MlpPolicy", "Pendulum-v1", seed=0, **{**tiny_kwargs, "ensemble_size": 5, "num_particles": 5, "learning_starts": 30}
    )
    model.learn(250)  # 50 steps into the second episode, planning with that episode's member
    assert model._plan_state is not None and model._plan_state[1][0] >= 0
    seen: list[tuple[np.ndarray, ...]] = []
    plan = model.policy.plan

    def recording_plan(obs: np.ndarray, state: Any, episode_start: Any, **kwargs: Any) -> Any:
        action, new_state = plan(obs, state, episode_start, **kwargs)
        seen.append(tuple(np.array(part, copy=True) for part in state) + (np.array(episode_start),))
        return action, new_state

    model.policy.plan = recording_plan  # type: ignore[method-assign,assignment]
    model.learn(40)  # resets the env: 30 random steps, then plans inside the new episode
    mean, members, _, episode_start = seen[0]
    fresh_mean, fresh_members, _ = model.policy.initial_state(1)
    assert members.tolist() == fresh_members.tolist() == [-1] and not episode_start.any()
    np.testing.assert_array_equal(mean, fresh_mean)
    assert all(state[1][0] == seen[1][1][0] >= 0 for state in seen[1:])  # then one member for the episode


def test_an_mpc_episode_cut_by_the_reset_after_load_is_followed_by_the_actors(tiny_kwargs, tmp_path) -> None:
    kwargs = {**tiny_kwargs, "distill": True, "actor_epochs": 2, "label_states_per_iter": 10, "relabel": "member"}
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    model.learn(450)  # MPC from 400: cut there
    assert model._actor_episodes_left.tolist() == [0] and model._planned_in_episode.all()
    model.save(tmp_path / "cut")
    model.learn(1)  # the same process: the reset ends the MPC episode, the actor's comes next
    loaded = PSMPC.load(tmp_path / "cut", env="Pendulum-v1")
    loaded.learn(1)  # whether the planner acted in the episode was not saved: the loaded model planned again
    assert loaded._actor_episodes_left.tolist() == model._actor_episodes_left.tolist() == [1]


def test_an_episode_cut_by_a_new_learns_reset_counts_towards_the_next_refit(tiny_kwargs) -> None:
    """Not counted, the cut episode moved every later refit from after an actor episode to after an MPC one."""
    kwargs = {**tiny_kwargs, "distill": True, "actor_epochs": 2, "label_states_per_iter": 10, "relabel": "member"}
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    model.learn(450)  # refit at 400 after the actor's episode; MPC from 400, cut at 450 by the next learn's reset
    updates = model._n_updates
    model.learn(210)  # the actor's episode (0-200), then the refit
    assert model._n_updates == updates + 1


def record_refit_steps(model: PSMPC) -> list[int]:
    """The env steps at which ``model`` refits from now on, appended as they come."""
    steps: list[int] = []
    train = model.train

    def recording_train() -> None:
        steps.append(model.num_timesteps)
        train()

    model.train = recording_train  # type: ignore[method-assign]
    return steps


def test_with_two_envs_a_refit_comes_after_each_envs_mpc_and_actor_episodes(tiny_kwargs) -> None:
    kwargs = {**tiny_kwargs, "distill": True, "actor_epochs": 2, "label_states_per_iter": 10, "relabel": "member"}
    env = make_vec_env(lambda: gym.make("Pendulum-v1", max_episode_steps=50), n_envs=2, seed=0)
    model = PSMPC("MlpPolicy", env, seed=0, **kwargs)
    fits = record_refit_steps(model)
    model.learn(420)  # 2 envs of 50-step episodes: MPC from step 25 of each, the actor's from 50, MPC from 100, ...
    assert fits == [50, 200, 400]  # [50, 100, 200, 300, 400]: a refit between each env's MPC and actor episodes


def test_with_envs_of_unequal_episodes_every_finished_episode_counts_towards_a_refit(tiny_kwargs) -> None:
    # Two envs ending on one step took the count past the threshold (1 -> 3 of 2), and the refit zeroed it: 50
    # episodes gave 20 refits instead of the 25 that train_freq documents.
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: PointEnv(max_steps=10), lambda: PointEnv(max_steps=15)])
    model = PSMPC("MlpPolicy", env, seed=0, reward_fn=point_reward, **{**tiny_kwargs, "learning_starts": 2})
    fits = record_refit_steps(model)
    model.learn(2 * 300)  # 300 steps of each env: 30 + 20 episodes, after a first fit at the first step
    assert fits[0] == 2 and model._episode_num == 50
    assert len(fits) - 1 == 50 // model._episodes_per_iteration == 25


def test_the_reward_check_runs_again_on_an_env_given_by_load_or_set_env(tiny_kwargs, tmp_path) -> None:
    import warnings

    from gymnasium.wrappers import TransformReward

    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(60)
    model.save(tmp_path / "m.zip")

    def scaled() -> gym.Env:
        return TransformReward(gym.make("Pendulum-v1"), lambda r: 0.1 * float(r))

    # A loaded model refits at the end of each episode (train_freq=1): 200 Pendulum steps reach the first one.
    with pytest.warns(UserWarning, match="does not reproduce the rewards"):
        PSMPC.load(tmp_path / "m.zip", env=scaled()).learn(200, reset_num_timesteps=False)
    loaded = PSMPC.load(tmp_path / "m.zip")
    loaded.set_env(scaled())
    with pytest.warns(UserWarning, match="does not reproduce the rewards"):
        loaded.learn(200, reset_num_timesteps=False)
    with warnings.catch_warnings():  # the env the model was trained on: no warning
        warnings.filterwarnings("error", message=".*does not reproduce the rewards.*")
        PSMPC.load(tmp_path / "m.zip", env="Pendulum-v1").learn(200, reset_num_timesteps=False)


def test_a_replay_buffer_saved_in_the_model_file_is_loaded_with_it(tiny_kwargs, tmp_path) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(80)
    model.save(tmp_path / "m.zip", include=["replay_buffer"])  # as SAC offers
    loaded = PSMPC.load(tmp_path / "m.zip", env="Pendulum-v1")
    for saved, restored in zip(model.replay_buffer.all_transitions(), loaded.replay_buffer.all_transitions()):
        np.testing.assert_array_equal(restored, saved)
    assert loaded.replay_buffer.size() == 80
    with pytest.raises(ValueError, match="replay buffer saved in this model's file.*n_envs 1"):
        PSMPC.load(tmp_path / "m.zip", env=make_vec_env("Pendulum-v1", n_envs=2))
    model.save(tmp_path / "plain.zip")  # the default: no buffer in the file, an empty one on load
    assert PSMPC.load(tmp_path / "plain.zip").replay_buffer.size() == 0


def test_the_mpc_policy_can_be_called_like_other_sb3_policies(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(60)
    obs = th.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, -2.0]])
    with th.no_grad():
        actions = model.policy(obs, deterministic=True)
    assert actions.shape == (2, 1) and bool((actions.abs() <= 2.0).all())
    np.testing.assert_allclose(actions.numpy(), model.policy.predict(obs.numpy(), deterministic=True)[0], atol=1e-6)


def test_learn_mujoco_env_and_sb3_tools(tiny_kwargs, tmp_path) -> None:
    env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0)
    eval_env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=1)
    eval_cb = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=150, log_path=str(tmp_path), deterministic=True, verbose=0)
    ckpt = CheckpointCallback(save_freq=150, save_path=str(tmp_path / "ckpt"), save_replay_buffer=True)
    model = MPC("MlpPolicy", env, seed=0, **tiny_kwargs)
    assert model.env_id == "InvertedPendulum-v5" and model.exploration == "none"
    model.learn(300, callback=[eval_cb, ckpt])
    assert len(eval_cb.evaluations_results) == 2
    saved = sorted(os.listdir(tmp_path / "ckpt"))
    assert any(f.endswith("_steps.zip") for f in saved) and any("replay_buffer" in f for f in saved)
    buffer_file = next(f for f in saved if "replay_buffer" in f)
    fresh = MPC("MlpPolicy", env, seed=0, **tiny_kwargs)
    fresh.load_replay_buffer(str(tmp_path / "ckpt" / buffer_file), truncate_last_traj=True)  # SB3's signature
    # Callbacks run once the step is stored: the buffer holds every step of the checkpoint's count.
    assert fresh.replay_buffer.num_transitions() in (150, 300)


def test_a_checkpoint_on_an_episodes_last_step_resumes_where_the_live_run_went_on(tiny_kwargs, tmp_path) -> None:
    """SAC's order (callbacks before the step is stored) saved Pendulum's 200th step without its transition and
    without the episode it ended, so a resumed run planned where the live one played the actor, and planned on the
    old model where the live one refitted."""
    kwargs = {**tiny_kwargs, "distill": True, "actor_epochs": 2, "label_states_per_iter": 10, "relabel": "member"}
    ckpt = CheckpointCallback(save_freq=200, save_path=str(tmp_path), save_replay_buffer=True)
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    model.learn(410, callback=ckpt)  # an MPC episode, the actor's from step 200, a refit at 400

    def resume(steps: int) -> PSMPC:
        resumed = PSMPC.load(tmp_path / f"rl_model_{steps}_steps.zip", env="Pendulum-v1")
        resumed.load_replay_buffer(tmp_path / f"rl_model_replay_buffer_{steps}_steps.pkl")
        assert resumed.num_timesteps == resumed.replay_buffer.num_transitions() == steps
        assert resumed._episode_num == steps // 200
        return resumed

    after_mpc = resume(200)
    assert after_mpc._actor_episodes_left.tolist() == [1] and not after_mpc._refit_due()
    after_mpc.learn(10, reset_num_timesteps=False)
    assert not after_mpc._planned_in_episode.any()  # the actor acted, as in the live run
    after_actor = resume(400)
    assert after_actor._refit_due()
    updates = after_actor._n_updates
    after_actor.learn(10, reset_num_timesteps=False)
    assert after_actor._n_updates == updates + 1 == model._n_updates


def test_psmpc_learns_the_point_task(tiny_kwargs) -> None:
    """A real (small) learning check: after a few episodes the planner holds the point near 0, random does not."""
    kwargs = {**tiny_kwargs, "horizon": 8, "population_size": 64, "num_elites": 8, "cem_iterations": 3, "model_epochs": 15}
    model = PSMPC("MlpPolicy", PointEnv(), reward_fn=point_reward, seed=1, **kwargs)
    model.learn(400)
    env = PointEnv()
    env.reset(seed=5)
    planned, _ = evaluate_policy(model, env, n_eval_episodes=3, deterministic=True)
    assert isinstance(planned, float)  # the mean return (a list only with return_episode_rewards=True)
    rng = np.random.default_rng(0)

    def baseline(act) -> float:
        env.reset(seed=5)
        returns = []
        for _ in range(3):
            obs, total, done = env.reset()[0], 0.0, False
            while not done:
                obs, r, term, trunc, _ = env.step(act(obs))
                total += r
                done = term or trunc
            returns.append(total)
        return float(np.mean(returns))

    random_return = baseline(lambda obs: rng.uniform(-1, 1, 1))
    idle_return = baseline(lambda obs: np.zeros(1))
    print(f"point task: planner {planned:.2f}, random {random_return:.2f}, zero action {idle_return:.2f}")
    assert planned > random_return + 1.0
    assert planned > idle_return + 1.0


def test_thompson_member_fixed_per_episode(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **{**tiny_kwargs, "ensemble_size": 4, "num_particles": 4})
    model.learn(60)
    obs = np.zeros((1, 3), dtype=np.float32)
    _, state = model.policy.plan(obs, None, np.array([True]), thompson=True)
    member = state[1][0]
    assert 0 <= member < 4
    for _ in range(5):
        _, state = model.policy.plan(obs, state, np.array([False]), thompson=True)
        assert state[1][0] == member
    drawn = set()
    for _ in range(40):
        _, state = model.policy.plan(obs, state, np.array([True]), thompson=True)
        drawn.add(int(state[1][0]))
    assert drawn == {0, 1, 2, 3}  # j ~ Unif(1..M)
    _, state = model.policy.plan(obs, state, np.array([True]), thompson=False)
    assert state[1][0] == -1  # plain MPC / evaluation plans with the whole ensemble


def test_stochastic_predict_explores_as_the_model_does(tiny_kwargs) -> None:
    """``predict(deterministic=False)`` plans with the episode's Thompson member for PSMPC (so a user's own
    rollout loop explores as ``learn`` does), with the whole ensemble for MPC and after ``exploration="none"``."""
    kwargs = {**tiny_kwargs, "ensemble_size": 4, "num_particles": 4}
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    model.learn(60)
    obs = np.array([[0.3, -0.9, 0.4]], dtype=np.float32)
    with th.no_grad():  # members that disagree, so that the member planned with shows in the action
        for j in range(4):
            model.policy.ensemble.biases[-1][j, 0, 2] += 3.0 * (j - 1.5)
    _, state = model.predict(obs, episode_start=np.array([True]), deterministic=False)
    assert state is not None and 0 <= state[1][0] < 4
    mean, _, elites = state

    def first_action(j: int) -> float:
        th.manual_seed(123)
        action, next_state = model.predict(obs, (mean, np.array([j]), elites), np.array([False]), deterministic=False)
        assert next_state is not None and next_state[1].tolist() == [j]  # the member is kept within the episode
        return float(action.ravel()[0])

    per_member = [first_action(j) for j in range(4)]
    assert len(set(per_member)) == 4, per_member
    th.manual_seed(123)
    expected, _ = model.policy.plan(obs, (mean, np.array([2]), elites), np.array([False]), thompson=True)
    assert per_member[2] == pytest.approx(float(expected.ravel()[0]))
    model.exploration = "none"
    # model.policy follows at once: its own predict, evaluate_policy on it and its save file (before, only after a
    # model.predict had copied the setting over).
    _, state = model.policy.predict(obs, episode_start=np.array([True]), deterministic=False)
    assert state is not None and state[1].tolist() == [-1]
    _, state = model.predict(obs, episode_start=np.array([True]), deterministic=False)
    assert state is not None and state[1].tolist() == [-1]
    with pytest.raises(ValueError, match="exploration must be one of"):
        model.exploration = "ucb"
    assert model.exploration == model.policy.exploration == "none"
    mpc = MPC("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    mpc.learn(60)
    _, state = mpc.predict(obs, episode_start=np.array([True]), deterministic=False)
    assert state is not None and state[1].tolist() == [-1]
    with pytest.raises(ValueError, match="MPC plans without posterior sampling"):  # MPC.load then refused its file
        mpc.exploration = "thompson"
    assert mpc.exploration == mpc.policy.exploration == "none"


def test_actions_come_back_in_the_action_spaces_dtype_as_sacs_do(tiny_kwargs) -> None:
    env = PointEnv()
    env.action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)
    model = PSMPC("MlpPolicy", env, seed=0, reward_fn=point_reward, **tiny_kwargs)
    model.learn(60)
    obs = np.array([0.2, -0.1], dtype=np.float32)
    for deterministic in (True, False):
        action, _ = model.predict(obs, deterministic=deterministic)
        assert action.dtype == np.float64 and action.shape == (1,)  # was float32
        actions, _ = model.predict(obs[None].repeat(2, axis=0), deterministic=deterministic)
        assert actions.dtype == np.float64 and actions.shape == (2, 1)


def test_saturated_actions_stay_inside_a_float64_box(tiny_kwargs) -> None:
    """Planner and actor clip in float32: cast to a float64 Box with high 0.3, a saturated action was 0.30000001,
    outside the space (SAC clips in the space's own dtype)."""
    env = PointEnv()
    env.action_space = spaces.Box(-0.3, 0.3, (1,), np.float64)

    def push_high(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return action[..., 0]  # the best plan sits on the upper bound

    kwargs = {**tiny_kwargs, "population_size": 64, "num_elites": 2, "cem_iterations": 10}  # enough to reach the bound
    model = PSMPC("MlpPolicy", env, seed=0, reward_fn=push_high, distill=True, **kwargs)
    model.learn(60)
    assert model.policy.actor is not None
    planned = []
    for obs in np.random.default_rng(0).uniform(-5.0, 5.0, (10, 2)).astype(np.float32):
        action, _ = model.predict(obs, deterministic=True)
        assert action.dtype == np.float64 and env.action_space.contains(action), action
        planned.append(float(action[0]))
        far, _ = model.policy.actor.predict(obs * 50.0, deterministic=True)  # a saturated tanh
        assert far.dtype == np.float64 and env.action_space.contains(far), far
    assert 0.3 in planned, planned  # some did saturate: the case that left the space


def test_a_state_of_another_number_of_parts_is_refused_by_name(tiny_kwargs) -> None:
    """An LSTM's (h, c) or a truncated plan state passed state_fits' zip (it stops at the shorter sequence) and
    failed later in an unpacking error that named nothing."""
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    obs = np.array([[0.3, -0.9, 0.4]], dtype=np.float32)
    _, state = model.predict(obs, episode_start=np.array([True]), deterministic=True)
    assert state is not None
    wrong_states: list[Any] = [state[:2], (*state, state[2])]
    for wrong in wrong_states:
        assert not model.policy.state_fits(wrong)
        with pytest.raises(ValueError, match=r"\(plan_mean, member, kept_elites\) triple"):
            model.predict(obs, state=wrong, episode_start=np.array([False]), deterministic=True)


def test_predict_state_warm_start_and_determinism(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(60)
    obs = np.array([1.0, 0.0, 0.5], dtype=np.float32)
    a1, s1 = model.predict(obs, deterministic=True)
    a2, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)  # no state: a pure function of weights and observation
    assert a1.shape == (1,)
    assert s1 is not None
    plan, members, _ = s1
    assert plan.shape == (1, tiny_kwargs["horizon"], 1) and members.tolist() == [-1]
    a3, s3 = model.predict(obs, state=s1, episode_start=np.array([False]), deterministic=True)
    a4, _ = model.predict(obs, state=s1, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_array_equal(a4, a1)  # episode start resets the warm start
    batch, state = model.predict(np.stack([obs, obs]), deterministic=True)
    assert state is not None
    assert batch.shape == (2, 1) and state[0].shape[0] == 2
    # Each row of a deterministic batch is planned as if alone: its action depends on its own observation only.
    other = np.array([0.0, 1.0, -2.0], dtype=np.float32)
    np.testing.assert_array_equal(batch, np.stack([a1, a1]))
    mixed, mixed_state = model.predict(np.stack([other, obs]), deterministic=True)
    np.testing.assert_array_equal(mixed[1], a1)
    np.testing.assert_array_equal(mixed[0], model.predict(other, deterministic=True)[0])
    # ... and so is each row's warm-started next call.
    stepped, _ = model.predict(
        np.stack([other, obs]), state=mixed_state, episode_start=np.array([False, False]), deterministic=True
    )
    np.testing.assert_array_equal(stepped[1], a3)


@pytest.mark.parametrize("optimizer", ["cem", "icem"])
def test_without_warm_start_every_plan_starts_afresh_and_the_option_survives_save_load(
    tiny_kwargs, tmp_path, optimizer: str
) -> None:
    tiny_kwargs["policy_kwargs"]["warm_start"] = False
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, optimizer=optimizer, **tiny_kwargs)
    model.learn(60)
    path = tmp_path / "cold.zip"
    model.save(path)
    loaded = PSMPC.load(path)
    assert loaded.policy.warm_start is False
    obs = np.array([[1.0, 0.0, 0.5]], dtype=np.float32)
    fresh_mean, _, fresh_elites = model.policy.initial_state(1)
    for policy_model in (model, loaded):
        first, state = policy_model.predict(obs, deterministic=True)
        assert state is not None
        np.testing.assert_array_equal(state[0], fresh_mean)
        np.testing.assert_array_equal(state[2], fresh_elites)
        # A chained call plans from the fresh start, so it repeats the stateless action.
        second, _ = policy_model.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)
        np.testing.assert_array_equal(second, first)
    # Thompson sampling keeps its episode's member though the plan starts afresh.
    _, state = model.policy.plan(obs, thompson=True)
    member = state[1].copy()
    assert member[0] >= 0
    _, state = model.policy.plan(obs, state, np.array([False]), thompson=True)
    np.testing.assert_array_equal(state[1], member)
    # With the warm start (the default) the same weights' chained call plans from the shifted plan instead.
    warm = PSMPC.load(path, custom_objects={"policy_kwargs": {**model.policy_kwargs, "warm_start": True}})
    first, state = warm.predict(obs, deterministic=True)
    assert state is not None
    assert not np.array_equal(state[0], fresh_mean)
    second, _ = warm.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)
    assert not np.array_equal(second, first)
    with pytest.raises(ValueError, match="warm_start must be True or False"):
        PSMPC("MlpPolicy", "Pendulum-v1", policy_kwargs={"warm_start": "false"})


def test_observation_seeded_noise_is_deterministic_per_observation_and_survives_save_load(tiny_kwargs, tmp_path) -> None:
    tiny_kwargs["policy_kwargs"]["deterministic_noise"] = "observation"
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(60)
    model.save(tmp_path / "noise.zip")
    loaded = PSMPC.load(tmp_path / "noise.zip")
    assert loaded.policy.deterministic_noise == "observation"
    fixed = PSMPC.load(
        tmp_path / "noise.zip", custom_objects={"policy_kwargs": {**model.policy_kwargs, "deterministic_noise": "fixed"}}
    )
    observations = np.array([[np.cos(a), np.sin(a), 0.3] for a in np.linspace(-3, 3, 8)], dtype=np.float32)
    seeded = [model.predict(obs[None], deterministic=True)[0] for obs in observations]
    # A pure function of weights and observation, after a save and load as well.
    for obs, action in zip(observations, seeded):
        np.testing.assert_array_equal(model.predict(obs[None], deterministic=True)[0], action)
        np.testing.assert_array_equal(loaded.predict(obs[None], deterministic=True)[0], action)
    # The same weights with the fixed samples plan otherwise: the noise is not the fixed seed's.
    assert any(not np.array_equal(fixed.predict(obs[None], deterministic=True)[0], a) for obs, a in zip(observations, seeded))
    with pytest.raises(ValueError, match="deterministic_noise must be one of"):
        PSMPC("MlpPolicy", "Pendulum-v1", policy_kwargs={"deterministic_noise": "random"})


def test_mpc_is_mpc_through_save_load_and_logs(tiny_kwargs, tmp_path) -> None:
    from sb3_psmpc import MPC

    psmpc = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    psmpc.save(tmp_path / "psmpc.zip")
    with pytest.raises(ValueError, match="PSMPC.load"):
        MPC.load(tmp_path / "psmpc.zip")
    mpc = MPC("MlpPolicy", "Pendulum-v1", seed=0, tensorboard_log=str(tmp_path / "tb"), **tiny_kwargs)
    mpc.learn(60)
    assert [p.name for p in (tmp_path / "tb").iterdir()] == ["MPC_1"]
    mpc.save(tmp_path / "mpc.zip")
    assert MPC.load(tmp_path / "mpc.zip").exploration == "none"


@pytest.mark.parametrize("learning_starts", [0, 1])
def test_learning_starts_below_a_fit_acts_randomly_until_it_can_fit(tiny_kwargs, learning_starts: int) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **{**tiny_kwargs, "learning_starts": learning_starts})
    model.learn(30)
    assert bool(model.policy.ensemble.fitted) and model.num_timesteps == 30


def test_wrapped_env_reward_mismatch_warns(tiny_kwargs) -> None:
    import warnings

    from gymnasium.wrappers import TransformReward

    scaled = TransformReward(gym.make("Pendulum-v1"), lambda r: 0.1 * float(r))
    with pytest.warns(UserWarning, match="does not reproduce the rewards"):
        PSMPC("MlpPolicy", scaled, seed=0, **tiny_kwargs).learn(60)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*does not reproduce the rewards.*")
        PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs).learn(60)
        PSMPC("MlpPolicy", "HalfCheetah-v5", seed=0, **tiny_kwargs).learn(60)  # approximate, within its tolerance


def test_our_arm_gets_the_exact_reward_check_and_is_made_from_its_id_without_importing_envs(tiny_kwargs, tmp_path) -> None:
    import subprocess
    import sys
    import warnings

    # PSMPC (and load) take our env ids as they take gymnasium's, with no `import sb3_psmpc.envs` first: in a fresh
    # interpreter, where nothing has registered them yet.
    arm = "'sb3_psmpc/Arm7DoFReach-v0'"
    for script in (
        f"from sb3_psmpc import PSMPC; PSMPC('MlpPolicy', {arm}, ensemble_size=1, num_particles=1).save('arm.zip')",
        f"from sb3_psmpc import PSMPC; PSMPC.load('arm.zip', env={arm})",
    ):
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
    model = PSMPC("MlpPolicy", "sb3_psmpc/Arm7DoFReach-v0", seed=0, **tiny_kwargs)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*does not reproduce the rewards.*")
        model.learn(60)
    # 2% more reward: off by ~0.02 a step against a reward std of ~0.3. The approximate (locomotion) check lets
    # that through; the arm's reward is exact, so it must not.
    from gymnasium.wrappers import TransformReward

    scaled = TransformReward(gym.make("sb3_psmpc/Arm7DoFReach-v0"), lambda r: 1.02 * float(r))
    with pytest.warns(UserWarning, match="does not reproduce the rewards"):
        PSMPC("MlpPolicy", scaled, seed=0, **tiny_kwargs).learn(60)


def test_an_env_made_with_another_control_weight_is_not_planned_with_the_ids_reward(tiny_kwargs, tmp_path) -> None:
    # gym.make("Hopper-v5", ctrl_cost_weight=0.1) kept the id's reward (weight 1e-3) and its termination, with no
    # word: the first fit's loose check of the locomotion rewards let a 100x weight through.
    hopper = gym.make("Hopper-v5", ctrl_cost_weight=0.1)
    with pytest.warns(UserWarning, match=r"made with ctrl_cost_weight=0\.1.*LEARN the reward.*no predicted state is terminal"):
        model = PSMPC("MlpPolicy", hopper, seed=0, **tiny_kwargs)
    assert model.policy.learn_reward and model.policy.planner.evaluator.termination_fn is None
    model.save(tmp_path / "hopper.zip")
    with pytest.warns(UserWarning, match="made with ctrl_cost_weight"):
        loaded = PSMPC.load(tmp_path / "hopper.zip")  # no env: the file keeps the choice
    assert loaded.policy.learn_reward and loaded.policy.planner.evaluator.termination_fn is None
    # The user's own reward for these settings: only the termination is then unknown.
    with pytest.warns(UserWarning, match="no termination_fn= given") as caught:
        model = PSMPC("MlpPolicy", hopper, reward_fn=lambda o, a, n: -(a**2).sum(-1), seed=0, **tiny_kwargs)
    assert not any("LEARN" in str(w.message) for w in caught) and not model.policy.learn_reward
    # The default weight given by name is the id's own setting: its reward applies.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = PSMPC("MlpPolicy", gym.make("Hopper-v5", ctrl_cost_weight=1e-3, reset_noise_scale=0.01), **tiny_kwargs)
    assert not model.policy.learn_reward and model.policy.planner.evaluator.termination_fn is not None


def test_a_model_given_an_env_made_with_other_reward_settings_by_load_or_set_env_says_so(tiny_kwargs, tmp_path) -> None:
    # The model keeps the reward it was trained with (a learned-reward head would not fit its weights), but
    # load(env=...) and set_env took an env with another goal velocity or control weight without a word.
    model = PSMPC("MlpPolicy", "MountainCarContinuous-v0", seed=0, **tiny_kwargs)
    model.save(tmp_path / "car.zip")
    other = gym.make("MountainCarContinuous-v0", goal_velocity=0.05)
    with pytest.warns(UserWarning, match=r"reward and termination known for 'MountainCarContinuous-v0'.*goal_velocity=0\.05"):
        PSMPC.load(tmp_path / "car.zip", env=other)
    with pytest.warns(UserWarning, match="made with goal_velocity=0.05"):
        model.set_env(gym.make("MountainCarContinuous-v0", goal_velocity=0.05))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.set_env(gym.make("MountainCarContinuous-v0", goal_velocity=np.float32(0.0)))  # the default


def test_a_termination_that_disagrees_with_the_envs_warns_at_the_first_fit(tiny_kwargs) -> None:
    class NeverTerminates(gym.Wrapper):
        def step(self, action):  # type: ignore[no-untyped-def]
            obs, reward, _, truncated, info = self.env.step(action)
            return obs, reward, False, truncated, info

    with pytest.warns(UserWarning, match="disagrees with the env's own terminations"):
        PSMPC("MlpPolicy", NeverTerminates(gym.make("InvertedPendulum-v5")), seed=0, **tiny_kwargs).learn(60)


def test_save_load_roundtrip_identical_actions_and_continue(tiny_kwargs, tmp_path) -> None:
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    model = PSMPC("MlpPolicy", env, seed=0, **tiny_kwargs)
    model.learn(250)
    obs = env.reset()
    assert isinstance(obs, np.ndarray)
    actions, _ = model.predict(obs, deterministic=True)
    path = tmp_path / "psmpc.zip"
    model.save(path)
    loaded = PSMPC.load(path, env=env)
    assert loaded.horizon == model.horizon and loaded.exploration == "thompson"
    for key, value in model.policy.state_dict().items():
        th.testing.assert_close(loaded.policy.state_dict()[key], value, msg=key)
    assert bool(loaded.policy.ensemble.fitted)
    th.testing.assert_close(loaded.policy.ensemble.input_std, model.policy.ensemble.input_std)
    assert loaded.policy.model_optimizer.state_dict()["state"], "Adam moments restored"
    loaded_actions, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(loaded_actions, actions)
    params = loaded.get_parameters()
    assert set(params) == {"policy", "policy.model_optimizer"}
    loaded.set_env(env)
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps == 350


def test_a_load_that_goes_on_with_the_episode_keeps_its_thompson_member_and_plan(tiny_kwargs, tmp_path) -> None:
    # load(force_reset=False) continues the running episode; the member it was planned with was not saved, so a
    # new one was drawn mid-episode (and the warm start lost), against "one member for the whole episode".
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    model = PSMPC("MlpPolicy", env, seed=0, **{**tiny_kwargs, "ensemble_size": 5, "num_particles": 5})
    model.learn(250)  # 50 steps into an MPC episode
    assert model._plan_state is not None
    member, plan = int(model._plan_state[1][0]), model._plan_state[0].copy()
    model.save(tmp_path / "mid_episode.zip")
    members = []
    for seed in range(4):
        loaded = PSMPC.load(tmp_path / "mid_episode.zip", env=env, force_reset=False, seed=seed)
        assert loaded._plan_state is not None
        np.testing.assert_array_equal(loaded._plan_state[0], plan)
        loaded.learn(1, reset_num_timesteps=False)
        members.append(int(loaded._plan_state[1][0]))
    assert members == [member] * 4
    # Loaded with other planner settings, the saved plans and kept elites have other shapes: planned from, they
    # crashed at the episode's end (horizon) or the first plan (iCEM's elites); the member is still the episode's.
    for settings in ({"horizon": 3}, {"optimizer": "icem"}):
        other = PSMPC.load(tmp_path / "mid_episode.zip", env=env, force_reset=False, seed=0, **settings)
        other.learn(200, reset_num_timesteps=False)  # past the episode's end at step 400
        assert other._plan_state is not None and other._plan_state[0].shape[1] == other.policy.planner.horizon
        # A state threaded through predict from another planner is refused (it planned the old horizon forever).
        with pytest.raises(ValueError, match="was made by another planner"):
            other.predict(np.zeros((1, 3), np.float32), state=loaded._plan_state, episode_start=np.array([False]))
    reset = PSMPC.load(tmp_path / "mid_episode.zip", env=env, seed=0)  # force_reset: a new episode, a new draw
    reset.learn(1, reset_num_timesteps=False)
    assert reset._plan_state is not None and int(reset._plan_state[1][0]) >= 0


def test_no_transition_trained_on_by_one_refit_is_held_out_by_a_later_one(tiny_kwargs, monkeypatch) -> None:
    """Each refit drew a fresh random holdout, ~90% of it rows the previous weights had trained on; those weights
    are a candidate of early stopping, so they won on that flattered score and members kept them refit after refit
    (Pusher-v5: all 5 members in most refits after ~2,000 steps). The buffer's keys fix each transition's split for
    as long as it is stored, also across the ring buffer's wrap and with several envs."""
    env = make_vec_env(lambda: gym.make("Pendulum-v1", max_episode_steps=25), n_envs=2, seed=0)
    model = PSMPC("MlpPolicy", env, seed=0, buffer_size=160, **{**tiny_kwargs, "train_freq": 2})
    ensemble = model.policy.ensemble
    original_fit = ensemble.fit
    splits: list[tuple[set[bytes], set[bytes]]] = []

    def spy(obs, actions, next_obs, *args, holdout_keys=None, **kwargs):  # type: ignore[no-untyped-def]
        assert holdout_keys is not None and len(holdout_keys) == len(obs)
        rows = [o.tobytes() + a.tobytes() for o, a in zip(obs, actions)]
        held = holdout_keys < kwargs["holdout_ratio"]
        splits.append(({r for r, h in zip(rows, held) if h}, {r for r, h in zip(rows, held) if not h}))
        return original_fit(obs, actions, next_obs, *args, holdout_keys=holdout_keys, **kwargs)

    monkeypatch.setattr(ensemble, "fit", spy)
    model.learn(300)  # 160 slots: the ring buffer wraps
    assert len(splits) >= 3 and all(held for held, _ in splits)
    for (_, trained), (held, _) in zip(splits, splits[1:]):
        assert not trained & held


def test_each_refit_uses_the_models_weight_decay_also_after_load(tiny_kwargs, tmp_path) -> None:
    """The Adam of the policy (restored on load, with its moments) kept the weight decay it was built with:
    PSMPC.load(path, weight_decay=0.0) reported 0.0 and refitted with the saved 5e-5."""
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, weight_decay=5e-5, **tiny_kwargs)
    model.learn(60)
    model.save(tmp_path / "m.zip")
    loaded = PSMPC.load(tmp_path / "m.zip", env="Pendulum-v1", weight_decay=0.0)
    fits = loaded._n_updates
    loaded.learn(200, reset_num_timesteps=False)  # the episode's end refits
    assert loaded._n_updates > fits
    assert [group["weight_decay"] for group in loaded.policy.model_optimizer.param_groups] == [0.0]
    model.weight_decay = 1e-3  # set on the model: the next refit uses it
    model.learn(200, reset_num_timesteps=False)
    assert [group["weight_decay"] for group in model.policy.model_optimizer.param_groups] == [1e-3]


def test_planner_options_of_policy_kwargs_survive_save_load(tiny_kwargs, tmp_path) -> None:
    """risk_aversion and iCEM's act_on reach the evaluator and optimizer, and a loaded model plans with them."""
    tiny_kwargs["policy_kwargs"].update(risk_aversion=0.5, optimizer_kwargs={"act_on": "elite-mean", "beta": 1.0})
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, optimizer="icem", **tiny_kwargs)
    model.learn(60)  # fitted after 50 random steps, then planned with the options
    path = tmp_path / "psmpc.zip"
    model.save(path)
    loaded = PSMPC.load(path)
    for policy in (model.policy, loaded.policy):
        assert policy.evaluator.risk_aversion == 0.5
        optimizer = policy.planner.optimizer
        assert isinstance(optimizer, ICEMOptimizer)
        assert optimizer.act_on == "elite-mean" and optimizer.beta == 1.0
    obs = np.array([[0.3, -0.9, 0.4]], dtype=np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    without_risk = {k: v for k, v in model.policy_kwargs.items() if k != "risk_aversion"}
    plain = PSMPC.load(path, custom_objects={"policy_kwargs": without_risk})
    plain_optimizer = plain.policy.planner.optimizer
    assert isinstance(plain_optimizer, ICEMOptimizer)
    assert plain.policy.evaluator.risk_aversion == 0.0 and plain_optimizer.act_on == "elite-mean"
    # Only risk_aversion differs, and the plan with it differs: the option acts, the load does not undo it.
    assert not np.array_equal(plain.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    # Random shooting takes no optimizer_kwargs: the refusal's own fix loads the file as random shooting.
    with pytest.raises(TypeError, match="custom_objects"):
        PSMPC.load(path, optimizer="random")
    without_options = {k: v for k, v in model.policy_kwargs.items() if k != "optimizer_kwargs"}
    shooting = PSMPC.load(path, optimizer="random", custom_objects={"policy_kwargs": without_options})
    assert type(shooting.policy.planner.optimizer).__name__ == "RandomShootingOptimizer"


def test_the_callers_policy_kwargs_changed_after_construction_change_neither_the_model_nor_its_save_file(
    tiny_kwargs, tmp_path
) -> None:
    policy_kwargs = tiny_kwargs["policy_kwargs"]
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    net_arch = list(model.policy.net_arch)
    policy_kwargs["warm_start"] = False  # e.g. load_hyperparams' dict reused for a second model
    policy_kwargs["net_arch"] = [16]
    assert model.policy_kwargs.get("warm_start", True) is True
    model.save(tmp_path / "m.zip")
    loaded = PSMPC.load(tmp_path / "m.zip")  # the old code saved net_arch [16]: the weights no longer fitted
    assert loaded.policy.warm_start is True and list(loaded.policy.net_arch) == net_arch


def test_policy_kwargs_that_psmpc_builds_itself_are_refused_not_silently_used(tiny_kwargs, tmp_path) -> None:
    # They replaced PSMPC's own setting: model.horizon said 5 while the planner planned 9, and load(horizon=...) did nothing.
    for key, value, named in (
        ("horizon", 9, "horizon"),
        ("model_learning_rate", 0.1, "learning_rate"),
        ("actor_kwargs", {}, "actor_learning_rate"),
    ):
        with pytest.raises(ValueError, match=named):
            PSMPC("MlpPolicy", "Pendulum-v1", **{**tiny_kwargs, "policy_kwargs": {**tiny_kwargs["policy_kwargs"], key: value}})
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    path = tmp_path / "psmpc.zip"
    model.save(path)
    assert PSMPC.load(path, horizon=12).policy.planner.horizon == 12
    with pytest.raises(ValueError, match="custom_objects"):
        PSMPC.load(path, custom_objects={"policy_kwargs": {**model.policy_kwargs, "horizon": 9}})


@pytest.mark.parametrize("net_arch", ["64", [16.7], [0], [32, -1], [True]])
def test_a_net_arch_that_is_not_a_list_of_positive_widths_is_refused(tiny_kwargs, net_arch: Any) -> None:
    with pytest.raises(ValueError, match="net_arch must be a list of positive int"):
        PSMPC("MlpPolicy", "Pendulum-v1", **{**tiny_kwargs, "policy_kwargs": {"net_arch": net_arch}})
    with pytest.raises(ValueError, match="actor's net_arch"):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, **{**tiny_kwargs, "policy_kwargs": {"actor_net_arch": net_arch}})


def test_n_envs_batched_learning(tiny_kwargs) -> None:
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = PSMPC("MlpPolicy", env, seed=0, **tiny_kwargs)
    model.learn(120)
    assert model.replay_buffer.num_transitions() == 120
    assert model._plan_state is not None
    members = model._plan_state[1]
    assert members.shape == (2,) and (members >= 0).all()


@pytest.mark.parametrize("optimizer", ["icem", "random"])
def test_learn_with_every_optimizer_and_distillation(tiny_kwargs, optimizer: str) -> None:
    # iCEM carries elites between calls: learn() updates the plan state per env, so its shape must be stable
    # (an MPC episode beside an actor episode updates a subset of envs).
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = PSMPC(
        "MlpPolicy", env, seed=0, optimizer=optimizer, distill=True, actor_epochs=1, label_states_per_iter=2, **tiny_kwargs
    )
    model.learn(500)
    assert model.replay_buffer.num_transitions() == 500
    assert model._plan_state is not None
    kept = model._plan_state[2]
    assert kept.shape[1] == (model.policy.planner.optimizer.kept_count if optimizer == "icem" else 0)


def test_sac_in_the_same_harness(tiny_kwargs) -> None:
    """SAC and PSMPC take the same env, callbacks and evaluation."""
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    for algo in (PSMPC("MlpPolicy", env, seed=0, **tiny_kwargs), SAC("MlpPolicy", env, seed=0, learning_starts=20)):
        algo.learn(60, callback=HookRecorder())
        mean, _ = evaluate_policy(algo, env, n_eval_episodes=1)
        assert np.isfinite(mean)


def test_learned_reward_for_unknown_env_warns(tiny_kwargs) -> None:
    with pytest.warns(UserWarning, match="LEARN the reward"):
        model = PSMPC("MlpPolicy", PointEnv(), seed=0, **tiny_kwargs)
    assert model.policy.ensemble.learn_reward and model.policy.ensemble.out_dim == 3
    model.learn(90)
    action, _ = model.predict(np.zeros(2, dtype=np.float32), deterministic=True)
    assert action.shape == (1,)


def test_yaml_hyperparams() -> None:
    kwargs = load_hyperparams("Pendulum-v1")
    assert "n_timesteps" not in kwargs and kwargs["horizon"] > 0
    assert load_hyperparams("Pendulum-v1", with_meta=True)["n_timesteps"] == 2000
    model = PSMPC("MlpPolicy", "Pendulum-v1", **kwargs)
    assert model.policy.net_arch == kwargs["policy_kwargs"]["net_arch"]
    with pytest.raises(KeyError, match="available"):
        load_hyperparams("NoSuchEnv-v0")


def test_class_defaults_are_pets() -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1")
    assert (model.ensemble_size, model.horizon, model.population_size, model.num_elites) == (5, 30, 500, 50)
    assert (model.cem_iterations, model.num_particles) == (5, 20)
    assert model.policy.net_arch == [200, 200, 200, 200] and model.policy.activation == "silu"


def test_psmpc_on_our_arm_env_uses_exact_fk_reward(tiny_kwargs) -> None:
    import sb3_psmpc.envs  # noqa: F401
    from sb3_psmpc.envs import arm_reward

    model = PSMPC("MlpPolicy", "sb3_psmpc/Arm7DoFReach-v0", seed=0, **tiny_kwargs)
    assert model.policy.reward_fn is arm_reward and not model.policy.learn_reward
    model.learn(160)
    assert model.replay_buffer.num_transitions() == 160 and model._n_updates == 2


def test_learning_rate_schedule_is_followed_by_each_refit_and_logged(tiny_kwargs, monkeypatch) -> None:
    from sb3_psmpc.dynamics import ProbabilisticEnsemble

    rates: list[float] = []
    fit = ProbabilisticEnsemble.fit

    def spy(self, *args, **kwargs):
        rates.append(kwargs["learning_rate"])
        return fit(self, *args, **kwargs)

    monkeypatch.setattr(ProbabilisticEnsemble, "fit", spy)
    model = PSMPC(
        "MlpPolicy", PointEnv(), seed=0, learning_rate=lambda progress: 1e-3 * progress, reward_fn=point_reward, **tiny_kwargs
    )
    capture = CaptureLog()
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(200)
    assert len(rates) >= 3
    # Progress falls with the env steps, so a linear schedule gives a strictly falling rate, below the start.
    assert all(later < earlier for earlier, later in zip(rates, rates[1:])), rates
    assert rates[0] < 1e-3
    assert [values["train/learning_rate"] for values in capture.dumps if "train/learning_rate" in values] == rates


def test_under_vecnormalize_predict_and_eval_callback_plan_on_raw_observations(tiny_kwargs) -> None:
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    model = PSMPC("MlpPolicy", env, seed=0, **tiny_kwargs)
    seen: list[np.ndarray] = []
    plan = model.policy.plan

    def spy(obs, *args, **kwargs):
        seen.append(np.array(obs))
        return plan(obs, *args, **kwargs)

    model.policy.plan = spy  # type: ignore[method-assign]
    # SB3's usual set-up for SAC: the eval env normalises with the training env's statistics (synced each eval).
    eval_env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=1), training=False, norm_reward=False)
    model.learn(150, callback=EvalCallback(eval_env, eval_freq=150, n_eval_episodes=1, verbose=0))
    assert len(seen) > 200  # the learn steps after learning_starts and a 200-step evaluation episode
    # Pendulum's cos and sin are within [-1, 1] raw; normalised with these statistics they are not.
    assert max(float(np.abs(s[:, :2]).max()) for s in seen) <= 1.0 + 1e-5
    raw = np.array([[0.6, -0.8, 1.5]], dtype=np.float32)
    normalised = env.normalize_obs(raw)
    assert isinstance(normalised, np.ndarray)
    assert np.abs(normalised[:, :2]).max() > 1.0 + 1e-3  # the check above could fail
    from_env, _ = model.predict(normalised, deterministic=True)
    from_raw, _ = model.policy.predict(raw, deterministic=True)
    np.testing.assert_allclose(from_env, from_raw, atol=1e-6)


class _IntegerCounter(gym.Env):
    """Integer observations (t, 7), t one higher each step: every stored transition's delta is (1, 0)."""

    observation_space = spaces.Box(-1000, 1000, (2,), np.int64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = int(self.np_random.integers(0, 50))
        return np.array([self.t, 7], dtype=np.int64), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        return np.array([self.t, 7], dtype=np.int64), 0.0, self.t % 5 == 0, False, {}


def test_under_vecnormalize_an_integer_terminal_observation_is_stored_as_its_integer(tiny_kwargs) -> None:
    """The terminal observation is un-normalised from VecNormalize's output: 5 came back as 4.9999995, and the
    buffer's integer arrays stored 4, a delta of 0 for the model to learn."""
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env(lambda: gym.wrappers.TimeLimit(_IntegerCounter(), 4), n_envs=2, seed=0), clip_obs=1e6)
    model = PSMPC("MlpPolicy", env, learn_reward=True, seed=0, **{**tiny_kwargs, "learning_starts": 10_000})
    model.learn(150)
    data = model.replay_buffer.all_transitions()
    ended = model.replay_buffer.dones[: model.replay_buffer.size()].reshape(-1) > 0.5
    assert ended.sum() > 20
    np.testing.assert_array_equal(data.next_obs - data.obs, np.tile([1, 0], (len(data.obs), 1)))


def test_a_model_trained_under_vecnormalize_needs_its_statistics_to_predict_after_load(tiny_kwargs, tmp_path) -> None:
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    model = PSMPC("MlpPolicy", env, seed=0, **tiny_kwargs)
    model.learn(80)
    model.save(tmp_path / "model.zip")
    env.save(str(tmp_path / "stats.pkl"))
    normalised = env.normalize_obs(np.array([[0.6, -0.8, 1.5]], dtype=np.float32))
    expected, _ = model.predict(normalised, deterministic=True)

    # Loaded without an env, predict cannot know that its input is normalised: it must say so, not plan on it.
    loaded = PSMPC.load(tmp_path / "model.zip")
    with pytest.raises(ValueError, match=r"VecNormalize.*set_env"):
        loaded.predict(normalised, deterministic=True)
    eval_env = VecNormalize.load(str(tmp_path / "stats.pkl"), make_vec_env("Pendulum-v1", n_envs=1, seed=1))
    eval_env.training = False
    with pytest.raises(ValueError, match="VecNormalize"):
        evaluate_policy(loaded, eval_env, n_eval_episodes=1)
    loaded.set_env(eval_env)
    np.testing.assert_allclose(loaded.predict(normalised, deterministic=True)[0], expected, atol=1e-6)
    # A raw env attached instead: its observations are raw, and predict takes them as they are.
    raw_env = PSMPC.load(tmp_path / "model.zip", env="Pendulum-v1")
    raw = eval_env.unnormalize_obs(normalised)
    np.testing.assert_allclose(raw_env.predict(raw, deterministic=True)[0], expected, atol=1e-6)
    raw_env.save(tmp_path / "raw.zip")  # now a model of a raw env: loaded alone, it takes raw observations
    np.testing.assert_allclose(PSMPC.load(tmp_path / "raw.zip").predict(raw, deterministic=True)[0], expected, atol=1e-6)
    # An observation VecNormalize clipped has lost its raw value: predict says so (it planned from a wrong state).
    clipped = np.array([[env.clip_obs, 0.0, -env.clip_obs]], dtype=np.float32)
    with pytest.warns(UserWarning, match="clipped by VecNormalize"):
        model.predict(clipped, deterministic=True)


class JumpAtTheEnd(gym.Env):
    """Observations near 0, but the terminal one jumps to 50: a crash state VecNormalize clips at clip_obs."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.normal(0.0, 0.1, 2).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        done = self.t >= 20
        obs = np.full(2, 50.0) if done else self.np_random.normal(0.0, 0.1, 2)
        return obs.astype(np.float32), 0.0, done, False, {}


def x_cost(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    return -(next_obs[:, 0] ** 2)


def test_a_terminal_observation_clipped_by_vecnormalize_is_left_out_not_stored_wrong(tiny_kwargs) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([JumpAtTheEnd, JumpAtTheEnd]), norm_obs=True, norm_reward=False)
    model = PSMPC("MlpPolicy", venv, reward_fn=x_cost, seed=0, **{**tiny_kwargs, "learning_starts": 200})
    with pytest.warns(UserWarning, match=r"VecNormalize clipped the terminal observation.*clip_obs"):
        model.learn(100)
    data = model.replay_buffer.all_transitions()
    # 50 steps per env, episodes of 20: the 2 x 2 terminal transitions are lost to the clip, the rest is kept.
    assert len(data.obs) == 100 - 4
    assert np.abs(data.next_obs).max() < 2.0  # no clipped-then-unnormalised crash state passed for a raw one
    assert not data.terminated.any()

    # With a clip wide enough for the crash state, the raw terminal observation is recovered and stored.
    venv = VecNormalize(DummyVecEnv([JumpAtTheEnd]), norm_obs=True, norm_reward=False, clip_obs=1e6)
    model = PSMPC("MlpPolicy", venv, reward_fn=x_cost, seed=0, **{**tiny_kwargs, "learning_starts": 200})
    model.learn(40)
    data = model.replay_buffer.all_transitions()
    assert len(data.obs) == 40
    np.testing.assert_allclose(data.next_obs[data.terminated], 50.0, rtol=1e-4)


def test_a_replay_buffer_pickled_before_lost_transitions_were_tracked_still_loads(tiny_kwargs, tmp_path) -> None:
    import pickle

    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(30)
    state = dict(model.replay_buffer.__dict__)
    del state["lost"]  # as a buffer saved by an earlier version holds it
    old = object.__new__(type(model.replay_buffer))
    old.__dict__.update(state)
    restored = pickle.loads(pickle.dumps(old))
    assert restored.num_transitions() == 30
    np.testing.assert_array_equal(restored.all_transitions().obs, model.replay_buffer.all_transitions().obs)


def test_giving_the_known_reward_as_reward_fn_leaves_the_random_phase_of_the_seed_as_it_was(tiny_kwargs) -> None:
    # The reward_fn / termination_fn shape probe sampled the spaces after the seed was set: the same seed then took
    # other random actions when the same reward was passed by hand.
    from sb3_psmpc.rewards import pendulum_reward

    runs = []
    extras: tuple[dict[str, Any], ...] = (
        {},
        {"reward_fn": pendulum_reward, "termination_fn": lambda o, a, n: th.zeros(len(o), dtype=th.bool)},
    )
    for extra in extras:
        model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **{**tiny_kwargs, "learning_starts": 40}, **extra)
        model.learn(30)
        runs.append(model.replay_buffer.all_transitions().actions)
    assert len(runs[0]) == 30 and np.array_equal(runs[0], runs[1])


def test_an_env_whose_episodes_never_end_is_warned_about(tiny_kwargs, monkeypatch) -> None:
    """Refits count finished episodes: an env without a time limit was fitted once, on the random phase, and then
    planned on that model for good without a word (SAC's updates count steps)."""
    import sb3_psmpc.psmpc as psmpc_module

    monkeypatch.setattr(psmpc_module, "NO_EPISODE_END_WARNING_STEPS", 30)
    model = PSMPC("MlpPolicy", PointEnv(max_steps=10**9), seed=0, reward_fn=point_reward, **tiny_kwargs)
    with pytest.warns(UserWarning, match=r"No episode has ended in the 30 env steps .* train_freq=1 .* time limit"):
        model.learn(100)
    assert model._n_updates == 1  # the one fit, after the random phase
    ending = PSMPC("MlpPolicy", PointEnv(max_steps=25), seed=0, reward_fn=point_reward, **tiny_kwargs)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="No episode has ended")
        ending.learn(100)
    assert ending._n_updates > 1


def test_plan_time_per_action_is_learns_own_planning_since_the_last_row(tiny_kwargs) -> None:
    """It was the policy's lifetime average, EvalCallback's plans (deterministic, row by row) included."""
    model = PSMPC(
        "MlpPolicy", PointEnv(max_steps=20), seed=0, reward_fn=point_reward, **{**tiny_kwargs, "learning_starts": 20}
    )
    capture = CaptureLog()
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    plan = model.policy.plan
    planned_by_learn: list[int] = []

    def timed_plan(obs, state, episode_start, deterministic=False, thompson=False):  # type: ignore[no-untyped-def]
        result = plan(obs, state, episode_start, deterministic, thompson)
        if deterministic:
            model.policy.plan_seconds += 100.0  # an evaluation's plans: 100 s each, on the policy's own clock
        else:
            model.policy.plan_seconds += 0.25 * len(obs)  # learn's: 0.25 s more per action
            planned_by_learn.append(len(obs))
        return result

    setattr(model.policy, "plan", timed_plan)  # noqa: B010  (an instance attribute: the class keeps its own)
    model.learn(100, callback=EvalCallback(PointEnv(max_steps=20), eval_freq=30, n_eval_episodes=1, verbose=0))
    logged = [values["time/plan_time_per_action"] for values in capture.dumps if "time/plan_time_per_action" in values]
    assert planned_by_learn and logged
    assert all(0.25 <= value < 1.0 for value in logged), logged  # 0.25 s plus the real planning, no evaluation's 100 s
