"""Each bad input gets an error that names the problem."""

from __future__ import annotations

import copy
import io
import json
import threading
import warnings
import zipfile
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import PointEnv, point_reward
from gymnasium import spaces

from sb3_psmpc import MPC, PSMPC


class SpaceEnv(gym.Env):
    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space | None = None) -> None:
        self.observation_space = observation_space
        self.action_space = action_space or spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


@pytest.mark.parametrize(
    "space,name",
    [
        (spaces.Discrete(4), "Discrete"),
        (spaces.MultiDiscrete([3, 3]), "MultiDiscrete"),
        (spaces.Box(0, 255, (32, 32, 3), np.uint8), "image"),
        (spaces.Dict({"a": spaces.Box(-1, 1, (2,)), "b": spaces.Box(-1, 1, (2,))}), "FlattenObservation"),
    ],
)
def test_unsupported_observation_spaces(space: spaces.Space, name: str) -> None:
    with pytest.raises(ValueError, match=name) as info:
        PSMPC("MlpPolicy", SpaceEnv(space), reward_fn=point_reward)
    assert "Box" in str(info.value)


def test_unsupported_action_space() -> None:
    env = SpaceEnv(spaces.Box(-1, 1, (2,), np.float32), spaces.Discrete(3))
    with pytest.raises(ValueError, match="Unsupported action space Discrete"):
        PSMPC("MlpPolicy", env, reward_fn=point_reward)


def test_nan_observation_names_the_step(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", PointEnv(nan_at=25), reward_fn=point_reward, **tiny_kwargs)
    with pytest.raises(ValueError, match=r"NaN or inf .* \(step 25\)"):
        model.learn(100)
    assert model.replay_buffer.num_transitions() == 24  # nothing corrupt was stored


class NaNOnSecondReset(PointEnv):
    """A broken reset: the env's second reset (an auto-reset inside learn) returns NaN."""

    def __init__(self) -> None:
        super().__init__(max_steps=20)
        self.resets = 0

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.resets += 1
        return (obs * np.nan if self.resets == 2 else obs), info


def test_nan_from_an_auto_reset_is_refused_before_it_is_stored(tiny_kwargs) -> None:
    # The step that ends episode 1 returns a finite terminal observation and a NaN reset observation: the
    # reset one would be stored as the next transition's obs and fitted on.
    model = PSMPC("MlpPolicy", NaNOnSecondReset(), reward_fn=point_reward, **{**tiny_kwargs, "learning_starts": 30})
    with pytest.raises(ValueError, match=r"NaN or inf in the observation of env\(s\) \[0\] after the env's reset \(step 20\)"):
        model.learn(60)
    assert model.replay_buffer.num_transitions() == 19  # the step that brought the NaN is refused whole
    assert np.isfinite(model.replay_buffer.all_transitions().obs).all()
    assert not model.policy.ensemble.fitted


def test_reward_fn_wrong_shape(tiny_kwargs) -> None:
    def column_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return -(next_obs[:, :1] ** 2)  # (N, 1) instead of (N,)

    with pytest.raises(ValueError, match=r"shape \(batch,\).*expected \(4,\)"):
        PSMPC("MlpPolicy", PointEnv(), reward_fn=column_reward, **tiny_kwargs)

    def log_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return th.log(-next_obs[:, 0].abs())  # NaN everywhere: the planner scored every candidate alike, silently

    with pytest.warns(UserWarning, match="reward_fn returned NaN or inf on every sample transition"):
        PSMPC("MlpPolicy", PointEnv(), reward_fn=log_reward, **tiny_kwargs)

    def angle_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return -(th.arccos(next_obs[:, 0]) ** 2)  # finite on every Pendulum state (cos in [-1, 1])

    import warnings

    def quadratic(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return -(next_obs**2).sum(dim=1)

    nominal = PointEnv()  # "unbounded" written as huge finite bounds: sampled there, a quadratic cost overflowed
    nominal.observation_space = spaces.Box(-np.finfo(np.float64).max, np.finfo(np.float64).max, (2,), np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # probed inside the space's bounds: no warning
        PSMPC("MlpPolicy", "Pendulum-v1", reward_fn=angle_reward, **tiny_kwargs)
        PSMPC("MlpPolicy", nominal, reward_fn=quadratic, **tiny_kwargs)


def test_fit_filter_of_the_wrong_shape_or_unknown_name(tiny_kwargs) -> None:
    def per_dim(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return np.abs(obs) < 1  # (N, 2) instead of (N,)

    # Refused when the model is built (tried on 4 made-up transitions of the spaces' shapes), not at the first refit.
    with pytest.raises(ValueError, match=r"fit_filter must return a bool mask of shape \(4,\) for 4 transitions"):
        PSMPC("MlpPolicy", PointEnv(), reward_fn=point_reward, fit_filter=per_dim, **tiny_kwargs)
    nothing = PSMPC("MlpPolicy", PointEnv(), reward_fn=point_reward, fit_filter=lambda o, a, n: o[:, 0] > 100, **tiny_kwargs)
    with pytest.raises(ValueError, match="fit_filter kept 0 of 50 transitions"):
        nothing.learn(60)
    with pytest.raises(ValueError, match="Unknown fit_filter name 'off-rail'"):
        PSMPC("MlpPolicy", "InvertedPendulum-v5", fit_filter="off-rail")


def test_terminal_cost_of_an_unknown_name_or_the_wrong_size() -> None:
    with pytest.raises(ValueError, match=r"Unknown terminal_cost name 'lqr'; known names: \['inverted_pendulum_lqr'\]"):
        PSMPC("MlpPolicy", "InvertedPendulum-v5", terminal_cost="lqr", _init_setup_model=False)
    # Pendulum-v1 observes 3 numbers: InvertedPendulum's 4 state weights do not fit it.
    with pytest.raises(ValueError, match=r"state_cost of 3 weights >= 0"):
        PSMPC("MlpPolicy", "Pendulum-v1", terminal_cost="inverted_pendulum_lqr")
    with pytest.raises(ValueError, match="terminal_cost must be None, a name"):
        PSMPC("MlpPolicy", "Pendulum-v1", terminal_cost=3)  # type: ignore[arg-type]  # wrong on purpose


def test_bad_option_values() -> None:
    with pytest.raises(ValueError, match="exploration"):
        PSMPC("MlpPolicy", "Pendulum-v1", exploration="ucb")
    with pytest.raises(ValueError, match="propagation"):
        PSMPC("MlpPolicy", "Pendulum-v1", propagation="fixed")
    with pytest.raises(ValueError, match="multiple of ensemble_size"):
        PSMPC("MlpPolicy", "Pendulum-v1", ensemble_size=3, num_particles=4)
    # Found at construction, not at the first refit after learning_starts steps.
    for ratio in (-0.1, 1.0, 1.5):
        with pytest.raises(ValueError, match=r"holdout_ratio must be in \[0, 1\)"):
            PSMPC("MlpPolicy", "Pendulum-v1", holdout_ratio=ratio)
    for patience in (0, -1):
        with pytest.raises(ValueError, match="patience must be an int >= 1"):
            PSMPC("MlpPolicy", "Pendulum-v1", patience=patience)
    # An MSE fit trains no variance: scoring its holdout by NLL would weigh errors by an untrained head.
    with pytest.raises(ValueError, match="model_selection='nll' needs model_loss='nll'"):
        PSMPC("MlpPolicy", "Pendulum-v1", model_loss="mse", model_selection="nll")


def test_unknown_env_in_load_hyperparams_reads_plainly() -> None:
    from sb3_psmpc import load_hyperparams

    with pytest.raises(KeyError) as info:
        load_hyperparams("NoSuchEnv-v0")
    assert str(info.value).startswith("No psmpc hyperparameters for 'NoSuchEnv-v0'")  # not wrapped in quotes


@pytest.fixture
def saved_model(tiny_kwargs, tmp_path):
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    model.learn(60)
    path = tmp_path / "model.zip"
    model.save(path)
    return path


def test_wrong_observation_shape_in_predict(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    for bad in (np.zeros(6, np.float32), np.zeros((3, 1), np.float32), np.zeros((2, 4), np.float32)):
        with pytest.raises(ValueError, match="Unexpected observation shape"):
            model.predict(bad, deterministic=True)


def test_wrong_observation_shape_under_vecnormalize_is_refused_before_it_is_broadcast(tiny_kwargs) -> None:
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    model = PSMPC("MlpPolicy", VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0)), seed=0, **tiny_kwargs)
    # Un-normalising broadcasts (1,) and (3, 1) to valid shapes: they must be refused first.
    for bad in (np.zeros(1, np.float32), np.zeros((3, 1), np.float32), np.zeros(4, np.float32)):
        with pytest.raises(ValueError, match="Unexpected observation shape"):
            model.predict(bad, deterministic=True)


def test_nan_observation_to_the_actor_is_refused(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, distill=True, **tiny_kwargs)
    model.act_with = "actor"
    assert model.actor is not None
    nan_obs = np.array([np.nan, 0.0, 0.0], np.float32)
    for deterministic in (True, False):
        with pytest.raises(ValueError, match="holds NaN or inf"):
            model.predict(nan_obs, deterministic=deterministic)
        with pytest.raises(ValueError, match="holds NaN or inf"):
            model.actor.predict(nan_obs[None], deterministic=deterministic)
        with pytest.raises(ValueError, match="holds NaN or inf"):  # a list went past the check, to [nan] or torch
            model.predict(nan_obs.tolist(), deterministic=deterministic)


def test_episode_start_of_the_wrong_length_is_named(tiny_kwargs) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    obs = np.zeros((1, 3), np.float32)
    _, state = model.predict(obs, deterministic=True)
    with pytest.raises(ValueError, match="episode_start has 3 entries but 1 observations were given"):
        model.predict(obs, state=state, episode_start=np.zeros(3, dtype=bool), deterministic=True)
    # With several envs a deterministic plan goes row by row: it sliced a wrong-length episode_start silently.
    two = np.zeros((2, 3), np.float32)
    for starts in (np.zeros(3, dtype=bool), np.zeros(1, dtype=bool)):
        for deterministic in (True, False):
            with pytest.raises(ValueError, match=f"episode_start has {len(starts)} entries but 2 observations"):
                model.predict(two, episode_start=starts, deterministic=deterministic)


def test_a_fit_on_no_transitions_says_how_many_it_needs() -> None:
    from sb3_psmpc.dynamics import ProbabilisticEnsemble

    empty = np.zeros((0, 2), np.float32)
    with pytest.raises(ValueError, match="fit\\(\\) needs at least 2 transitions, got 0"):  # not a numpy reshape error
        ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden_sizes=(8,)).fit(empty, empty[:, :1], empty)


@pytest.mark.parametrize(
    "name,bad",
    [
        ("actor_episodes_per_iter", -1),
        ("actor_epochs", 0),
        ("actor_batch_size", 0),
        ("label_states_per_iter", -1),
        ("label_max_age", 0),
        ("label_max_age", 1.5),
        ("actor_episodes_per_iter", 1.5),
    ],
)
def test_distillation_counts_are_checked(name: str, bad: Any) -> None:
    with pytest.raises(ValueError, match=f"{name} must be an int >= "):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, **{name: bad})


def test_distillation_without_any_label_or_rate_is_refused() -> None:
    with pytest.raises(ValueError, match="label_states_per_iter=0 with relabel='ensemble-mean' gives the actor no labels"):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, label_states_per_iter=0)
    PSMPC("MlpPolicy", "Pendulum-v1", distill=True, label_states_per_iter=0, relabel="executed")  # labels as it acts
    for rate in (0.0, float("inf")):  # inf failed at the actor's first fit, deep in torch
        with pytest.raises(ValueError, match="actor_learning_rate must be a finite number > 0"):
            PSMPC("MlpPolicy", "Pendulum-v1", distill=True, actor_learning_rate=rate)


def test_a_model_file_and_an_actor_file_are_told_apart(tiny_kwargs, tmp_path) -> None:
    from sb3_psmpc.policies import ActorPolicy

    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, distill=True, **tiny_kwargs)
    model.save(tmp_path / "model.zip")
    model.export_actor(tmp_path / "actor.zip")
    model.policy.save(str(tmp_path / "policy.zip"))
    for policy_file in ("actor.zip", "policy.zip"):  # model.policy.save's file was sent to ActorPolicy.load too
        with pytest.raises(ValueError, match=r"single policy saved by torch.*MPCPolicy.load.*ActorPolicy.load"):
            PSMPC.load(tmp_path / policy_file)
    with pytest.raises(ValueError, match=r"is a model file \(PSMPC.save\), not an ActorPolicy.*model.actor"):
        ActorPolicy.load(str(tmp_path / "model.zip"))
    (tmp_path / "half.zip").write_bytes((tmp_path / "actor.zip").read_bytes()[:300])
    with pytest.raises(ValueError, match="Could not load an ActorPolicy.*truncated or corrupt"):
        ActorPolicy.load(str(tmp_path / "half.zip"))


def test_a_policy_file_that_is_cut_flipped_or_another_policys_is_named(tiny_kwargs, tmp_path) -> None:
    from sb3_psmpc.policies import ActorPolicy, MPCPolicy

    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, distill=True, **tiny_kwargs)
    model.export_actor(tmp_path / "actor.pt")
    model.policy.save(str(tmp_path / "mpc.pt"))
    raw = (tmp_path / "actor.pt").read_bytes()
    for cut in (len(raw) // 10, len(raw) // 2, len(raw) - 30):  # torch's reader raises OSError on some of these
        (tmp_path / "cut.pt").write_bytes(raw[:cut])
        with pytest.raises(ValueError, match="Could not load an ActorPolicy.*truncated or corrupt"):
            ActorPolicy.load(str(tmp_path / "cut.pt"))
    # Flipped bytes in the stored weights: th.load alone would load them as other weights.
    with zipfile.ZipFile(tmp_path / "actor.pt") as archive:
        weights = max(archive.infolist(), key=lambda item: item.file_size)
        offset = weights.header_offset + 30 + len(weights.filename.encode()) + len(weights.extra)
    flipped = bytearray(raw)
    flipped[offset + 8 : offset + 16] = bytes(b ^ 0xFF for b in flipped[offset + 8 : offset + 16])
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match=r"Could not load an ActorPolicy.*corrupt .*CRC"):
        ActorPolicy.load(str(tmp_path / "flipped.pt"))
    with pytest.raises(ValueError, match=r"Could not load an ActorPolicy.*corrupt .*CRC"):  # a file object too
        ActorPolicy.load(io.BytesIO(bytes(flipped)))
    with open(tmp_path / "actor.pt", "rb") as file:  # a good one loads after its check
        assert isinstance(ActorPolicy.load(file), ActorPolicy)
    with pytest.raises(ValueError, match=r"holds no ActorPolicy .*model.policy.save is an MPCPolicy"):
        ActorPolicy.load(str(tmp_path / "mpc.pt"))
    with pytest.raises(ValueError, match=r"holds no MPCPolicy .*export_actor an ActorPolicy"):
        MPCPolicy.load(str(tmp_path / "actor.pt"))
    with pytest.raises(FileNotFoundError):
        ActorPolicy.load(str(tmp_path / "missing.pt"))
    assert isinstance(MPCPolicy.load(str(tmp_path / "mpc.pt")), MPCPolicy)  # the right files still load
    assert isinstance(ActorPolicy.load(str(tmp_path / "actor.pt")), ActorPolicy)


def test_a_policy_that_cannot_be_saved_leaves_the_file_at_its_path_as_it_was(tiny_kwargs, tmp_path) -> None:
    """policy.save opened (and so emptied) its file before pickling failed: a good file there was lost."""
    from sb3_psmpc.policies import ActorPolicy, MPCPolicy
    from sb3_psmpc.rewards import get_reward_spec

    spec = get_reward_spec("Pendulum-v1")
    assert spec is not None and spec.reward_fn is not None
    pendulum = spec.reward_fn
    # A lambda reward_fn is valid (PSMPC.save stores it by value): its policy saves and loads too.
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, reward_fn=lambda obs, act, nxt: pendulum(obs, act, nxt), **tiny_kwargs)
    model.learn(60)
    model.policy.save(str(tmp_path / "mpc.pt"))
    loaded = MPCPolicy.load(str(tmp_path / "mpc.pt"))
    obs = np.array([[0.6, 0.8, -0.3]], dtype=np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.policy.predict(obs, deterministic=True)[0])
    space = model.observation_space
    good = ActorPolicy(space, model.action_space)
    good.save(str(tmp_path / "actor.pt"))
    before = (tmp_path / "actor.pt").read_bytes()
    unsaveable = ActorPolicy(space, model.action_space, obs_features=lambda obs: obs[:, :1])
    with pytest.raises(ValueError, match="cannot be saved with the actor"):
        unsaveable.save(str(tmp_path / "actor.pt"))
    assert (tmp_path / "actor.pt").read_bytes() == before
    model.policy.reward_fn = lambda obs, act, nxt: pendulum(obs, act, nxt)
    model.policy.termination_fn = threading.Lock()  # type: ignore[assignment]  # nothing can pickle it
    with pytest.raises(TypeError):
        model.policy.save(str(tmp_path / "mpc.pt"))
    assert isinstance(MPCPolicy.load(str(tmp_path / "mpc.pt")), MPCPolicy)  # the earlier file is intact


def test_unknown_hyperparameter_file_is_named() -> None:
    from sb3_psmpc import load_hyperparams

    with pytest.raises(ValueError, match="No hyperparameter file for algo 'sac'"):
        load_hyperparams("Pendulum-v1", algo="sac")


def test_train_freq_and_learning_starts_are_checked() -> None:
    with pytest.raises(ValueError, match="train_freq"):
        PSMPC("MlpPolicy", "Pendulum-v1", train_freq=(1, "episode"))  # type: ignore[arg-type]  # SAC's form, refused
    with pytest.raises(ValueError, match="learning_starts"):
        PSMPC("MlpPolicy", "Pendulum-v1", learning_starts=-1)


def test_learn_without_an_env_says_so(saved_model) -> None:
    with pytest.raises(ValueError, match="set the environment"):
        PSMPC.load(saved_model).learn(10)


def test_truncated_save_file(saved_model) -> None:
    # A file cut after a whole policy.pth (a torch zip itself) was called "an exported actor": zipfile opened the
    # inner archive. (The pattern "|zip" matched the file's name, so this test passed on that wrong message.)
    data = saved_model.read_bytes()
    for eighths in range(1, 8):
        saved_model.write_bytes(data[: len(data) * eighths // 8])
        with pytest.raises(ValueError, match="the file is truncated or corrupt"):
            PSMPC.load(saved_model)
        with pytest.raises(ValueError, match="the file is truncated or corrupt"):
            PSMPC.load(io.BytesIO(saved_model.read_bytes()))


def test_set_parameters_from_a_file_that_does_not_fit_changes_nothing(saved_model, tiny_kwargs, tmp_path) -> None:
    # torch copied every tensor that fitted before raising on one that did not: a file of another ensemble size left
    # its bounds, normalisers and fitted flag on this model's random weights, and a later learn skipped the first fit.
    other = PSMPC("MlpPolicy", "Pendulum-v1", seed=1, **{**tiny_kwargs, "ensemble_size": 1})
    before = {key: value.clone() for key, value in other.policy.state_dict().items()}
    optimizer_before = copy.deepcopy(other.policy.model_optimizer.state_dict())
    with pytest.raises(RuntimeError, match=r"nothing was changed"):
        other.set_parameters(str(saved_model))
    assert all(th.equal(value, before[key]) for key, value in other.policy.state_dict().items())
    assert other.policy.model_optimizer.state_dict() == optimizer_before and not other.policy.ensemble.fitted
    # A file whose optimizer state does not fit its weights: SB3's DQN patch raised KeyError('policy.optimizer').
    wider = tmp_path / "shallower.zip"
    PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **{**tiny_kwargs, "policy_kwargs": {"net_arch": [32]}}).save(wider)
    mixed = tmp_path / "mixed.zip"
    with zipfile.ZipFile(saved_model) as own, zipfile.ZipFile(wider) as other_file, zipfile.ZipFile(mixed, "w") as out:
        for member in own.infolist():
            source = other_file if member.filename == "policy.model_optimizer.pth" else own
            out.writestr(member, source.read(member.filename))
    with pytest.raises(RuntimeError, match="optimizer state given do not fit"):
        PSMPC.load(mixed)
    # In place: the policy's weights load, then its optimizer's do not; the weights are put back.
    in_place = PSMPC("MlpPolicy", "Pendulum-v1", seed=3, **tiny_kwargs)
    before = {key: value.clone() for key, value in in_place.policy.state_dict().items()}
    with pytest.raises(RuntimeError, match="optimizer state given do not fit"):
        in_place.set_parameters(str(mixed))
    assert all(th.equal(value, before[key]) for key, value in in_place.policy.state_dict().items())
    assert not all(th.equal(value, PSMPC.load(saved_model).policy.state_dict()[key]) for key, value in before.items())


def test_load_refuses_misspelt_keyword_arguments(saved_model) -> None:
    # SB3 wrote them into the model's __dict__: load(path, horizn=7) planned with the saved horizon, without a word.
    with pytest.raises(TypeError, match=r"'horizn' \(did you mean 'horizon'\?\)"):
        PSMPC.load(saved_model, horizn=7)
    assert PSMPC.load(saved_model, horizon=7).horizon == 7
    # SB3 keeps this one as _stats_window_size: written as given it was never read.
    loaded = PSMPC.load(saved_model, env="Pendulum-v1", stats_window_size=5)
    loaded.learn(1)
    assert loaded.ep_info_buffer is not None and loaded.ep_info_buffer.maxlen == 5
    with pytest.raises(TypeError, match=r"'horizn' \(did you mean 'horizon'\?\)"):  # MPC's own __init__ takes **kwargs
        MPC.load(saved_model, horizn=7)


def test_a_wrong_env_is_not_called_a_corrupt_file(saved_model) -> None:
    # The file is fine: the error must name the env, not blame the file.
    with pytest.raises(ValueError) as excinfo:
        PSMPC.load(saved_model, env=object())  # type: ignore[arg-type]  # wrong on purpose
    assert "corrupt" not in str(excinfo.value)
    with pytest.raises(ValueError, match="[Ss]pace"):
        PSMPC.load(saved_model, env="MountainCarContinuous-v0")


def test_a_wrong_path_is_not_called_a_corrupt_file(tmp_path) -> None:
    with pytest.raises(FileNotFoundError):
        PSMPC.load(tmp_path / "no_such_model.zip")
    (tmp_path / "a_folder.zip").mkdir()
    with pytest.raises(IsADirectoryError):
        PSMPC.load(tmp_path / "a_folder.zip")


def test_missing_optimizer_or_spaces_is_a_corrupt_file(saved_model, tmp_path) -> None:
    no_optimizer = tmp_path / "no_optimizer.zip"
    rewrite_zip(saved_model, no_optimizer, lambda name, data: None if name == "policy.model_optimizer.pth" else data)
    with pytest.raises(ValueError, match=r"truncated or corrupt .*policy\.model_optimizer"):
        PSMPC.load(no_optimizer)

    def drop_space(name: str, payload: bytes) -> bytes:
        if name != "data":
            return payload
        data = json.loads(payload)
        del data["observation_space"]
        return json.dumps(data).encode()

    no_space = tmp_path / "no_space.zip"
    rewrite_zip(saved_model, no_space, drop_space)
    with pytest.raises(ValueError, match=r"truncated or corrupt .*observation_space"):
        PSMPC.load(no_space)


def test_a_distilled_model_without_its_actor_optimizer_is_a_corrupt_file(tiny_kwargs, tmp_path) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, distill=True, **tiny_kwargs)
    path = tmp_path / "distilled.zip"
    model.save(path)
    broken = tmp_path / "no_actor_optimizer.zip"
    rewrite_zip(path, broken, lambda name, data: None if name == "policy.actor.optimizer.pth" else data)
    with pytest.raises(ValueError, match=r"truncated or corrupt .*policy\.actor\.optimizer"):
        PSMPC.load(broken)


def test_load_from_an_env_id_and_from_a_file_object(saved_model) -> None:
    reference = PSMPC.load(saved_model)
    obs = np.array([0.3, -0.9, 0.5], dtype=np.float32)
    expected, _ = reference.predict(obs, deterministic=True)
    by_id = PSMPC.load(saved_model, env="Pendulum-v1")
    by_id_env = by_id.get_env()
    assert by_id_env is not None and by_id_env.num_envs == 1
    with open(saved_model, "rb") as f:
        from_file = PSMPC.load(io.BytesIO(f.read()))
    for model in (by_id, from_file):
        action, _ = model.predict(obs, deterministic=True)
        np.testing.assert_array_equal(action, expected)


def rewrite_zip(src_path, dst_path, edit) -> None:
    """Copy a save file, passing each member's bytes through ``edit(name, payload)``; ``None`` drops the member."""
    with zipfile.ZipFile(src_path) as src, zipfile.ZipFile(dst_path, "w") as dst:
        for item in src.infolist():
            payload = edit(item.filename, src.read(item.filename))
            if payload is not None:
                dst.writestr(item, payload)


def test_corrupt_weights_in_save_file(saved_model, tmp_path) -> None:
    broken = tmp_path / "broken.zip"
    rewrite_zip(saved_model, broken, lambda name, data: data[: len(data) // 3] if name == "policy.pth" else data)
    with pytest.raises(ValueError, match="truncated or corrupt"):
        PSMPC.load(broken)


def test_missing_weights_in_save_file(saved_model, tmp_path) -> None:
    broken = tmp_path / "no_weights.zip"
    rewrite_zip(saved_model, broken, lambda name, data: None if name == "policy.pth" else data)
    with pytest.raises(ValueError, match="truncated or corrupt"):
        PSMPC.load(broken)


def test_multidimensional_action_box_is_refused_at_construction() -> None:
    env = SpaceEnv(spaces.Box(-1, 1, (2,), np.float32), spaces.Box(-1, 1, (2, 1), np.float32))
    with pytest.raises(ValueError, match=r"1-D Box .*shape \(2, 1\)"):
        PSMPC("MlpPolicy", env, reward_fn=point_reward)


@pytest.mark.parametrize(
    "name", ["horizon", "cem_iterations", "population_size", "num_particles", "ensemble_size", "batch_size", "model_epochs"]
)
def test_sizes_below_one_are_refused(name: str) -> None:
    with pytest.raises(ValueError, match=f"{name} must be an int >= 1, got 0"):
        too_small: dict[str, Any] = {name: 0}
        PSMPC("MlpPolicy", "Pendulum-v1", **too_small)


@pytest.mark.parametrize(
    "name, bad, least",
    [("num_elites", 2.5, 1), ("num_elites", True, 1), ("buffer_size", 1, 2), ("buffer_size", 0, 2), ("buffer_size", -5, 2)],
)
def test_a_count_that_is_no_int_or_too_small_is_refused_at_construction(name: str, bad: Any, least: int) -> None:
    # num_elites=2.5 failed at the first plan with torch's topk error; buffer_size <= 1 kept one transition, so
    # the model never fitted and learn acted randomly for its whole budget without a word.
    with pytest.raises(ValueError, match=f"{name} must be an int >= {least}, got {bad!r}"):
        PSMPC("MlpPolicy", "Pendulum-v1", population_size=8, **{name: bad})


@pytest.mark.parametrize(
    "name, bad", [("learning_rate", -1e-3), ("learning_rate", float("nan")), ("weight_decay", None), ("weight_decay", -1e-5)]
)
def test_a_model_learning_rate_or_weight_decay_that_is_not_finite_and_non_negative_is_refused(name: str, bad: Any) -> None:
    # A negative rate ran gradient ascent on the NLL; NaN made the log-variance bounds NaN (at the first refit, after
    # learning_starts random steps); weight_decay=None failed inside Adam.
    with pytest.raises(ValueError, match=f"{name} must be a finite number >= 0"):
        PSMPC("MlpPolicy", "Pendulum-v1", **{name: bad})


def test_a_setting_built_into_the_planner_cannot_be_changed_on_a_built_model(tiny_kwargs, tmp_path) -> None:
    # model.horizon = 15 left the live planner at 5 but was saved: the loaded model planned with 15 (and a changed
    # ensemble_size made the file unloadable).
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    for name, value in (("horizon", 15), ("num_particles", 4), ("reward_fn", lambda o, a, n: -(n**2).sum(-1))):
        with pytest.raises(
            AttributeError, match=f"{name} is built into this model's planner.*load\\(path, {name}=\\.\\.\\.\\)"
        ):
            setattr(model, name, value)
    for name, value in (("ensemble_size", 3), ("learn_reward", True), ("distill", True)):  # the weights' shapes
        with pytest.raises(AttributeError, match=f"{name} is built into.*make a new model with it"):
            setattr(model, name, value)
    model.learning_starts = 10  # read live by learn: still settable
    model.save(tmp_path / "model.zip")
    loaded = PSMPC.load(tmp_path / "model.zip", horizon=7)  # the way to plan with another horizon
    assert loaded.horizon == 7 and loaded.policy.horizon == 7 and loaded.policy.planner.horizon == 7


def test_a_model_of_another_algorithm_is_named_not_called_corrupt(tmp_path) -> None:
    from stable_baselines3 import SAC

    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8])).save(tmp_path / "sac")
    with pytest.raises(ValueError, match="policy SACPolicy, not a PSMPC model") as info:
        PSMPC.load(tmp_path / "sac")
    assert "corrupt" not in str(info.value)


def test_an_object_that_cannot_be_unpickled_is_named_with_the_fix(saved_model, tmp_path) -> None:
    def break_reward_fn(name: str, payload: bytes) -> bytes:
        if name != "data":
            return payload
        data = json.loads(payload)
        # A pickled function whose module no longer has it, as after a refactor: unpickling raises AttributeError.
        data["reward_fn"] = {":type:": "<class 'function'>", ":serialized:": _pickled_missing_function()}
        return json.dumps(data).encode()

    broken = tmp_path / "moved_reward.zip"
    rewrite_zip(saved_model, broken, break_reward_fn)
    with pytest.raises(ValueError, match=r"Could not restore \['reward_fn'\].*custom_objects=\{'reward_fn': \.\.\.\}"):
        PSMPC.load(broken)
    loaded = PSMPC.load(broken, custom_objects={"reward_fn": None})
    assert loaded.reward_fn is None and not loaded.policy.learn_reward


def _pickled_missing_function(module: str = "sb3_psmpc.rewards", name: str = "no_such_reward") -> str:
    import base64

    # pickle's reference to a module attribute (protocol 0, GLOBAL) that the module no longer has.
    return base64.b64encode(f"c{module}\n{name}\n.".encode()).decode()


def _with_reward_fn_reference(saved_model, path, module: str, name: str):  # type: ignore[no-untyped-def]
    def set_reward_fn(member: str, payload: bytes) -> bytes:
        if member != "data":
            return payload
        data = json.loads(payload)
        data["reward_fn"] = {":type:": "<class 'function'>", ":serialized:": _pickled_missing_function(module, name)}
        return json.dumps(data).encode()

    rewrite_zip(saved_model, path, set_reward_fn)
    return path


def test_a_reward_fn_module_that_warns_on_import_loads_and_its_warning_is_passed_on(
    saved_model, tmp_path, monkeypatch
) -> None:
    # Every warning recorded while reading the file counted as an object not restored: the module's own notice
    # was reported as corrupt data, and a second load in the same process (module imported) succeeded.
    (tmp_path / "warning_reward_module.py").write_text(
        "import warnings\n"
        "warnings.warn('warning_reward_module: this reward API is experimental', UserWarning)\n"
        "def reward(obs, action, next_obs):\n"
        "    return -(next_obs[:, 0] ** 2)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    path = _with_reward_fn_reference(saved_model, tmp_path / "warning.zip", "warning_reward_module", "reward")
    with pytest.warns(UserWarning, match="this reward API is experimental"):
        loaded = PSMPC.load(path)
    assert loaded.reward_fn.__module__ == "warning_reward_module"


def test_a_reward_fn_whose_module_is_missing_is_named_with_the_fix(saved_model, tmp_path) -> None:
    path = _with_reward_fn_reference(saved_model, tmp_path / "missing.zip", "no_such_module_here", "reward")
    with pytest.raises(ValueError, match="refers to module 'no_such_module_here', which cannot be imported here"):
        PSMPC.load(path)


def test_the_reward_choice_is_saved_so_a_load_fits_the_weights(tiny_kwargs, tmp_path, monkeypatch) -> None:
    from sb3_psmpc import register_reward
    from sb3_psmpc.rewards import REWARD_SPECS

    env_id = "PointForLoadTest-v0"
    # A class is a valid entry point; gymnasium's EnvCreator protocol types it as a `(**kwargs) -> Env` callable.
    gym.register(env_id, entry_point=PointEnv, max_episode_steps=40)  # type: ignore[arg-type]
    try:
        # Trained with a registered reward; loaded where it is not registered: a clear error, not a size mismatch.
        register_reward(env_id, point_reward)
        model = PSMPC("MlpPolicy", env_id, seed=0, **tiny_kwargs)
        assert model.learn_reward is False
        model.learn(60)
        model.save(tmp_path / "known")
        monkeypatch.delitem(REWARD_SPECS, env_id)
        with pytest.raises(ValueError, match="No reward function for env 'PointForLoadTest-v0'.*register_reward"):
            PSMPC.load(tmp_path / "known")
        # Trained learning the reward; loaded where a reward is registered: still the learned-reward head.
        with pytest.warns(UserWarning, match="LEARN the reward"):
            learned = PSMPC("MlpPolicy", env_id, seed=0, **tiny_kwargs)
        learned.learn(60)
        learned.save(tmp_path / "learned")
        register_reward(env_id, point_reward)
        loaded = PSMPC.load(tmp_path / "learned")
        assert loaded.policy.learn_reward
        obs = np.array([0.5, -0.2], dtype=np.float32)
        np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], learned.predict(obs, deterministic=True)[0])
    finally:
        REWARD_SPECS.pop(env_id, None)
        gym.registry.pop(env_id, None)


def test_a_replay_buffer_of_another_env_or_n_envs_is_refused(tiny_kwargs, tmp_path) -> None:
    from stable_baselines3.common.env_util import make_vec_env

    pendulum = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, **tiny_kwargs)
    pendulum.learn(60)
    pendulum.save_replay_buffer(tmp_path / "buffer")
    with pytest.raises(ValueError, match=r"does not fit this model: it has observation space Box"):
        PSMPC("MlpPolicy", "MountainCarContinuous-v0", **tiny_kwargs).load_replay_buffer(tmp_path / "buffer")
    two_envs = PSMPC("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2), **tiny_kwargs)
    with pytest.raises(ValueError, match=r"n_envs 1 \(this model: 2\)"):
        two_envs.load_replay_buffer(tmp_path / "buffer")
    same = PSMPC("MlpPolicy", "Pendulum-v1", **tiny_kwargs)
    same.load_replay_buffer(tmp_path / "buffer")
    assert same.replay_buffer.num_transitions() == 60
    # A cut file, the checkpoint's model file given for its buffer (they lie side by side), another algorithm's
    # buffer: each was a bare pickle error, or a buffer that fails at the first refit.
    raw = (tmp_path / "buffer.pkl").read_bytes()
    (tmp_path / "cut.pkl").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="Could not load a replay buffer from .*cut.pkl.*truncated or corrupt"):
        same.load_replay_buffer(tmp_path / "cut.pkl")
    pendulum.save(tmp_path / "model.zip")
    with pytest.raises(ValueError, match="is a model file .PSMPC.save., not a replay buffer"):
        same.load_replay_buffer(tmp_path / "model.zip")
    from stable_baselines3 import SAC

    sac = SAC("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8]))
    sac.save_replay_buffer(tmp_path / "sac_buffer")
    with pytest.raises(ValueError, match="holds a ReplayBuffer, not this package's TransitionBuffer"):
        same.load_replay_buffer(tmp_path / "sac_buffer")
    assert same.replay_buffer.num_transitions() == 60  # the good buffer is kept
    # A buffer of another capacity keeps its own, as in SB3; model.buffer_size said the constructor's and was saved so.
    smaller = PSMPC("MlpPolicy", "Pendulum-v1", **{**tiny_kwargs, "buffer_size": 500})
    with pytest.warns(
        UserWarning,
        match=r"holds up to 1000000 transitions per env \(1000000 over its 1 envs\), not this model.s buffer_size=500",
    ):
        smaller.load_replay_buffer(tmp_path / "buffer")
    assert smaller.buffer_size == smaller.replay_buffer.buffer_size == 1_000_000
    # SB3 splits buffer_size over the envs: a 2-env model's own buffer (500 per env of 1,000) is no other capacity.
    two = PSMPC("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2), **{**tiny_kwargs, "buffer_size": 1000})
    two.save_replay_buffer(tmp_path / "two")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        two.load_replay_buffer(tmp_path / "two")
    assert two.buffer_size == 1000
    other = PSMPC("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2), **{**tiny_kwargs, "buffer_size": 600})
    with pytest.warns(UserWarning, match=r"holds up to 500 transitions per env \(1000 over its 2 envs\)"):
        other.load_replay_buffer(tmp_path / "two")
    assert other.buffer_size == 1000


def test_load_refuses_the_settings_the_constructor_refuses(saved_model) -> None:
    """SB3's load writes its keyword arguments into the model past the constructor: label_max_age=0 then dropped
    every label without a word, actor_episodes_per_iter=-1 made a refit due at every step."""
    for bad, message in (
        ({"label_max_age": 0}, "label_max_age must be an int >= 1, got 0"),
        ({"actor_episodes_per_iter": -1}, "actor_episodes_per_iter must be an int >= 0, got -1"),
        ({"actor_epochs": 0}, "actor_epochs must be an int >= 1, got 0"),
        ({"relabel": "all"}, "relabel must be one of"),
        ({"final_fresh_actor": True}, "True only with distill=True"),  # the saved model does not distil
    ):
        with pytest.raises(ValueError, match=message):
            PSMPC.load(saved_model, env="Pendulum-v1", **bad)
    assert PSMPC.load(saved_model, env="Pendulum-v1", actor_epochs=3).actor_epochs == 3


def test_distillation_refuses_an_action_dim_with_equal_bounds() -> None:
    """The actor rescales actions by the bounds' range: a dim with low == high made its labels NaN and crashed the
    first actor fit; the planner alone handles such a dim."""
    env = SpaceEnv(
        spaces.Box(-1, 1, (2,), np.float32), spaces.Box(np.array([-2.0, 1.5]), np.array([1.0, 1.5]), dtype=np.float32)
    )
    with pytest.raises(ValueError, match=r"dims \[1\] .* have low == high"):
        PSMPC("MlpPolicy", env, reward_fn=point_reward, distill=True)
    PSMPC("MlpPolicy", env, reward_fn=point_reward)  # no actor: accepted


def test_a_reward_fn_given_to_a_model_that_learns_its_reward_is_refused(tiny_kwargs, tmp_path) -> None:
    # The planner took the reward from the ensemble's head: the function was kept and saved as the model's
    # reward_fn, and never called (in the constructor, and through load's custom_objects).
    with pytest.raises(ValueError, match="reward_fn was given, but this model learns its reward"):
        PSMPC("MlpPolicy", PointEnv(), reward_fn=point_reward, learn_reward=True, **tiny_kwargs)
    with pytest.warns(UserWarning, match="will LEARN the reward"):
        learned = PSMPC("MlpPolicy", PointEnv(), seed=0, **tiny_kwargs)
    learned.save(tmp_path / "learned.zip")
    with pytest.raises(ValueError, match="reward_fn was given, but this model learns its reward"):
        PSMPC.load(tmp_path / "learned.zip", custom_objects={"reward_fn": point_reward})
    assert PSMPC.load(tmp_path / "learned.zip").policy.learn_reward  # the file itself loads
    # A file of the version that took both (it planned with the learned reward) loads as it planned, with a word.
    both = _with_reward_fn_reference(tmp_path / "learned.zip", tmp_path / "both.zip", "conftest", "point_reward")
    with pytest.warns(UserWarning, match="the unused reward_fn is dropped"):
        loaded = PSMPC.load(both)
    assert loaded.reward_fn is None and loaded.policy.learn_reward


class InfoReadingGoalEnv(gym.Env):
    """A 2-D reach GoalEnv whose compute_reward reads a control cost from ``info`` (the GoalEnv API allows it)."""

    observation_space = spaces.Dict(
        {key: spaces.Box(-5.0, 5.0, (2,), np.float32) for key in ("observation", "achieved_goal", "desired_goal")}
    )
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.position = np.zeros(2, np.float32)
        self.goal = self.np_random.uniform(-2, 2, 2).astype(np.float32)
        self.steps = 0
        return self._obs(), {}

    def _obs(self) -> dict[str, np.ndarray]:
        return {"observation": self.position.copy(), "achieved_goal": self.position.copy(), "desired_goal": self.goal.copy()}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.position = np.clip(self.position + 0.1 * np.asarray(action, np.float32), -5, 5)
        self.steps += 1
        info = {"ctrl_cost": float(0.1 * np.square(action).sum())}
        return self._obs(), float(self.compute_reward(self.position, self.goal, info)), False, self.steps >= 20, info

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        return -np.linalg.norm(achieved_goal - desired_goal, axis=-1) - info["ctrl_cost"]


def test_a_goal_env_whose_compute_reward_needs_info_and_a_vec_goal_env_are_named(tiny_kwargs, tmp_path) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    model = PSMPC("MlpPolicy", InfoReadingGoalEnv(), seed=0, **{**tiny_kwargs, "learning_starts": 30})
    # The planner calls compute_reward on predicted goals with info=None: the env's own TypeError came from deep
    # inside a plan.
    with pytest.raises(ValueError, match=r"compute_reward failed on a batch of predicted goals .*info=None"):
        model.learn(60)
    model.save(tmp_path / "goal.zip")
    # The constructor names a VecEnv of a GoalEnv; load(env=) and set_env gave SB3's "spaces do not match".
    vec_goal_env = DummyVecEnv([InfoReadingGoalEnv])
    for call in (lambda: model.set_env(vec_goal_env), lambda: PSMPC.load(tmp_path / "goal.zip", env=vec_goal_env)):
        with pytest.raises(ValueError, match="Pass a GoalEnv .* as a gymnasium.Env, not a VecEnv"):
            call()
