"""Guided policy optimization: the ActorPolicy, its training inside PSMPC, act_with, export."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_psmpc.envs  # noqa: F401  (registers the arm env that some tests make)
from sb3_psmpc import PSMPC
from sb3_psmpc.buffers import TransitionBuffer
from sb3_psmpc.policies import ActorPolicy

OBS = spaces.Box(-3.0, 3.0, (3,), np.float32)
ACT = spaces.Box(-2.0, 2.0, (2,), np.float32)


def known_controller(x: np.ndarray) -> np.ndarray:
    gain = np.array([[1.0, -0.5, 0.2], [0.0, 0.8, -1.0]])
    return np.clip(x @ gain.T, -2.0, 2.0).astype(np.float32)


def test_actor_imitates_a_known_controller() -> None:
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    states = rng.uniform(-2, 2, size=(3000, 3)).astype(np.float32)
    actor = ActorPolicy(OBS, ACT, net_arch=[64, 64], learning_rate=3e-3)
    first = actor.fit(states, known_controller(states), epochs=1, batch_size=128)
    last = actor.fit(states, known_controller(states), epochs=40, batch_size=128)
    assert last < first - 2.0  # the NLL falls (it is a log-density, so it goes well below zero)
    test = rng.uniform(-2, 2, size=(500, 3)).astype(np.float32)
    predicted, _ = actor.predict(test, deterministic=True)
    err = np.abs(predicted - known_controller(test))
    assert err.mean() < 0.08, err.mean()
    assert (predicted >= -2.0).all() and (predicted <= 2.0).all()
    sampled, _ = actor.predict(test, deterministic=False)
    assert (sampled >= -2.0).all() and (sampled <= 2.0).all()


@pytest.mark.parametrize("net_arch", [[32, 16], []])
def test_a_warm_refit_starts_from_the_function_the_actor_computed(net_arch: list[int]) -> None:
    # Algorithm 2 refits the warm actor on a D' whose normaliser moves: the refit must start where the actor was.
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    actor = ActorPolicy(OBS, ACT, net_arch=net_arch)
    first = rng.normal(0.0, 0.5, size=(400, 3)).astype(np.float32)
    actor.fit(first, known_controller(first), epochs=5)
    probe = rng.uniform(-2, 2, size=(200, 3)).astype(np.float32)
    before = actor.predict(probe, deterministic=True)[0]
    # Dim 0 moved by 2 of its old scales, dim 1 spread 3x, dim 2 narrowed 2x.
    second = rng.normal(0.0, 0.5, size=(400, 3)).astype(np.float32) * np.array([1.0, 3.0, 0.5], np.float32)
    second += np.array([1.0, 0.0, 0.0], np.float32)
    actor.fit(second, known_controller(second), epochs=0)
    np.testing.assert_allclose(actor.obs_mean.numpy(), second.mean(axis=0), atol=1e-6)  # the normaliser did move
    np.testing.assert_allclose(actor.predict(probe, deterministic=True)[0], before, atol=1e-5)  # NumPy path
    with th.no_grad():
        np.testing.assert_allclose(actor(th.as_tensor(probe)).numpy(), before, atol=1e-5)  # torch path


def test_actor_fits_1d_labels_of_a_1d_action_and_refuses_other_shapes() -> None:
    # (N,) labels of a 1-D action broadcast against the (N, 1) means to (N, N): every state was fitted to its
    # batch's average label, and the actor came out nearly constant, without an error.
    th.manual_seed(0)
    space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    states = np.random.default_rng(0).uniform(-1, 1, (256, 1)).astype(np.float32)
    labels = 0.8 * states
    actor = ActorPolicy(space, space, net_arch=[16, 16])
    actor.fit(states, labels.ravel(), epochs=100, batch_size=64)
    assert np.abs(actor.predict(states, deterministic=True)[0] - labels).mean() < 0.05
    log_prob = actor.log_prob(th.as_tensor(states[:5]), th.as_tensor(labels[:5].ravel()))
    th.testing.assert_close(log_prob, actor.log_prob(th.as_tensor(states[:5]), th.as_tensor(labels[:5])))
    with pytest.raises(ValueError, match=r"labels must have shape \(256, 1\) for 256 states, got \(256, 2\)"):
        actor.fit(states, np.hstack([labels, labels]))
    two = ActorPolicy(OBS, ACT, net_arch=[8])  # one observation and its action, as forward takes and gives them
    obs, action = th.zeros(3), th.tensor([0.5, -0.5])
    th.testing.assert_close(two.log_prob(obs, action), two.log_prob(obs[None], action[None])[0])


def test_the_actors_numpy_path_stays_inside_asymmetric_bounds_when_saturated() -> None:
    # unit * half_range + middle with tanh at exactly +-1 landed a float32 step past low or high (SB3 clips).
    rng = np.random.default_rng(0)
    for trial in range(200):
        low = np.float32(rng.uniform(-3, 3))
        high = np.float32(low + rng.uniform(0.01, 5))
        if trial == 0:  # in float32, -2 + (0.7 - -2) is 0.70000005
            low, high = np.float32(-2.0), np.float32(0.7)
        space = spaces.Box(np.array([low]), np.array([high]), dtype=np.float32)
        actor = ActorPolicy(spaces.Box(-1, 1, (2,), np.float32), space, net_arch=[4])
        with th.no_grad():
            actor.head.weight.zero_()
            actor.head.bias[0] = 50.0 if trial % 2 == 0 else -50.0
        action = actor.predict(np.zeros(2, np.float32), deterministic=True)[0]
        assert space.contains(action), (low, high, action)
        # forward, what ONNX exports, keeps the bounds too (it ended one float32 step past high), sampling as well.
        with th.no_grad():
            for deterministic in (True, False):
                exported = actor(th.zeros(1, 2), deterministic=deterministic).numpy()[0]
                assert space.contains(exported), (low, high, exported, deterministic)


def test_actor_fit_refuses_counts_that_train_nothing_before_anything_changes() -> None:
    # batch_size=-1 trained nothing and returned an NLL of 0; batch_size=0 raised in range() after the normaliser moved.
    actor = ActorPolicy(spaces.Box(-1, 1, (2,), np.float32), spaces.Box(-1, 1, (1,), np.float32), net_arch=[4])
    before = [p.clone() for p in actor.state_dict().values()]
    states, labels = np.random.default_rng(0).normal(size=(8, 2)) * 5.0, np.zeros((8, 1))
    for epochs, batch_size in ((1, -1), (1, 0), (-1, 4), (1, 2.0)):
        with pytest.raises(ValueError, match="epochs an int >= 0 and batch_size an int >= 1"):
            actor.fit(states, labels, epochs=epochs, batch_size=batch_size)  # type: ignore[arg-type]
    assert all(th.equal(a, b) for a, b in zip(before, actor.state_dict().values()))


def test_actor_saves_and_loads_alone(tmp_path) -> None:
    actor = ActorPolicy(OBS, ACT, net_arch=[16])
    states = np.random.default_rng(1).uniform(-2, 2, size=(200, 3)).astype(np.float32)
    actor.fit(states, known_controller(states), epochs=3)
    path = tmp_path / "actor.pt"
    actor.save(str(path))
    loaded = ActorPolicy.load(str(path))
    np.testing.assert_array_equal(loaded.predict(states, deterministic=True)[0], actor.predict(states, deterministic=True)[0])
    th.testing.assert_close(loaded.obs_std, actor.obs_std)


@pytest.mark.parametrize("activation", ["relu", "silu", "tanh", "elu"])
def test_actor_numpy_predict_matches_torch_and_follows_training(activation: str) -> None:
    actor = ActorPolicy(OBS, ACT, net_arch=[32, 16], activation=activation)
    rng = np.random.default_rng(2)
    states = rng.uniform(-2, 2, size=(64, 3)).astype(np.float32)

    def torch_actions(x: np.ndarray) -> np.ndarray:
        with th.no_grad():
            return actor(th.as_tensor(x), deterministic=True).numpy()

    before, _ = actor.predict(states, deterministic=True)
    np.testing.assert_allclose(before, torch_actions(states), atol=1e-5)
    single, _ = actor.predict(states[0], deterministic=True)
    assert single.shape == ACT.shape
    np.testing.assert_allclose(single, before[0], atol=1e-6)
    actor.fit(states, known_controller(states), epochs=3)  # new weights and normaliser: the NumPy copy must follow
    after, _ = actor.predict(states, deterministic=True)
    assert np.abs(after - before).max() > 1e-3
    np.testing.assert_allclose(after, torch_actions(states), atol=1e-5)
    # Weights swapped in from a vector (new storage, no version bump) and edited in place under no_grad.
    vector = th.nn.utils.parameters_to_vector(actor.parameters())
    th.nn.utils.vector_to_parameters(vector + 0.3, actor.parameters())
    np.testing.assert_allclose(actor.predict(states, deterministic=True)[0], torch_actions(states), atol=1e-5)
    with th.no_grad():
        actor.head.bias.add_(0.5)
    np.testing.assert_allclose(actor.predict(states, deterministic=True)[0], torch_actions(states), atol=1e-5)
    with pytest.raises(ValueError, match="observation"):
        actor.predict(np.zeros(4, np.float32), deterministic=True)  # wrong shape: SB3's own check still applies


def coordinate_gap(obs: th.Tensor) -> th.Tensor:
    """|x1 - x0|: a feature that no linear function of the observation equals."""
    return (obs[:, 1:2] - obs[:, :1]).abs()


def test_actor_features_let_a_linear_actor_fit_what_the_observation_alone_cannot(tmp_path) -> None:
    rng = np.random.default_rng(3)
    states = rng.uniform(-2, 2, size=(2000, 3)).astype(np.float32)
    gap = np.abs(states[:, 1:2] - states[:, :1])
    labels = np.repeat(2.0 * np.tanh(gap - 1.0), 2, axis=1).astype(np.float32)  # in ACT's [-2, 2]
    errors = {}
    for features in (None, coordinate_gap):
        th.manual_seed(0)
        actor = ActorPolicy(OBS, ACT, net_arch=[], learning_rate=1e-2, obs_features=features)  # tanh(linear)
        actor.fit(states, labels, epochs=30, batch_size=128)
        errors[features is None] = float(np.abs(actor.predict(states, deterministic=True)[0] - labels).mean())
    assert errors[False] < 0.05 < 0.3 < errors[True], errors
    # The features join the normaliser's inputs; the NumPy path computes them too; save/load keeps them.
    assert actor.obs_mean.shape == (4,)
    with th.no_grad():
        torch_actions = actor(th.as_tensor(states[:50])).numpy()
    np.testing.assert_allclose(actor.predict(states[:50], deterministic=True)[0], torch_actions, atol=1e-5)
    actor.save(str(tmp_path / "actor.pt"))
    loaded = ActorPolicy.load(str(tmp_path / "actor.pt"))
    assert loaded.obs_features is coordinate_gap
    np.testing.assert_array_equal(loaded.predict(states, deterministic=True)[0], actor.predict(states, deterministic=True)[0])


def test_actor_features_are_named_or_refused_clearly(tmp_path) -> None:
    with pytest.raises(ValueError, match="Unknown obs_features name 'no_such_features'"):
        ActorPolicy(OBS, ACT, obs_features="no_such_features")
    with pytest.raises(ValueError, match=r"obs_features must map \(N, 3\) observations to \(N, k\) features"):
        ActorPolicy(OBS, ACT, obs_features=lambda obs: obs.sum(dim=1))  # (N,), not (N, k)
    unsaveable = ActorPolicy(OBS, ACT, obs_features=lambda obs: obs[:, :1])  # works, but pickle cannot store it
    with pytest.raises(ValueError, match="cannot be saved with the actor.*register_actor_features"):
        unsaveable.save(str(tmp_path / "actor.pt"))
    assert not (tmp_path / "actor.pt").exists()
    arm = gym.make("sb3_psmpc/Arm7DoFReach-v0")
    actor = ActorPolicy(arm.observation_space, arm.action_space, net_arch=[32], obs_features="arm_fingertip_to_goal")
    assert actor.obs_mean.shape == (17 + 3,)
    # Its deterministic predict computes the features with their NumPy twin: the same actions as the torch path.
    states = np.stack([arm.reset(seed=seed)[0] for seed in range(40)]).astype(np.float32)
    states[:, 3:] += np.random.default_rng(5).normal(0.0, 0.5, size=(40, 14)).astype(np.float32)
    actor.fit(states, np.tanh(states[:, 3:10]), epochs=2)
    with th.no_grad():
        torch_actions = actor(th.as_tensor(states)).numpy()
    np.testing.assert_allclose(actor.predict(states, deterministic=True)[0], torch_actions, atol=1e-5)
    np.testing.assert_allclose(actor.predict(states[3], deterministic=True)[0], torch_actions[3], atol=1e-5)


def test_psmpc_actor_features_reach_the_actor_and_survive_save_and_load(tiny_kwargs, tmp_path) -> None:
    tiny_kwargs["policy_kwargs"]["actor_features"] = "pendulum_angle_for_test"
    from sb3_psmpc.rewards import register_actor_features

    register_actor_features("pendulum_angle_for_test", lambda obs: th.atan2(obs[:, 1:2], obs[:, :1]))
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, distill=True, actor_epochs=2, **tiny_kwargs)
    assert model.actor is not None and model.actor.obs_features == "pendulum_angle_for_test"
    model.learn(260)  # one actor fit inside learn, on the features too
    assert model.actor.obs_std.shape == (4,) and float(model.actor.obs_std[3]) != 1.0
    model.save(tmp_path / "m.zip")
    loaded = PSMPC.load(tmp_path / "m.zip")
    assert loaded.actor is not None and loaded.actor.obs_features == "pendulum_angle_for_test"
    obs = np.array([[0.6, 0.8, 0.3], [-1.0, 0.0, -2.0]], dtype=np.float32)
    before, after = model.actor.predict(obs, deterministic=True)[0], loaded.actor.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(after, before)


@pytest.fixture(scope="module")
def distilled():
    model = PSMPC(
        "MlpPolicy",
        "Pendulum-v1",
        seed=0,
        distill=True,
        actor_epochs=5,
        label_states_per_iter=8,
        **{**TINY, "policy_kwargs": {**TINY["policy_kwargs"], "actor_net_arch": [32, 32]}},
    )
    model.learn(650)
    return model


def test_distillation_trains_actor_inside_learn(distilled) -> None:
    model = distilled
    assert model.actor is not None and model.actor.net_arch == [32, 32]
    # learning_starts=50 random steps and a fit; the rest of episode 1 (to step 200) is MPC, 200-400 the actor,
    # then refit + distil at 400, 400-600 MPC, 600-650 the actor. Each distillation labelled 8 more states.
    assert model._n_updates == 2
    assert len(np.concatenate([c.states for c in model.replay_buffer.label_chunks])) == 8 * 2
    assert model._actor_episodes_left.tolist() == [1]  # in an actor episode now
    env = gym.make("Pendulum-v1")
    model.act_with = "actor"
    actor_return, _ = evaluate_policy(model, env, n_eval_episodes=1)
    direct, _ = evaluate_policy(model.actor, env, n_eval_episodes=1)
    assert np.isfinite(actor_return) and np.isfinite(direct)


def test_act_with_survives_save_load_and_export(distilled, tmp_path) -> None:
    model = distilled
    model.act_with = "actor"
    obs = np.array([0.5, 0.5, 0.1], dtype=np.float32)
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, model.actor.predict(obs, deterministic=True)[0])
    model.save(tmp_path / "m.zip")
    loaded = PSMPC.load(tmp_path / "m.zip")
    assert loaded.act_with == "actor" and loaded.distill
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)
    loaded.act_with = "planner"
    planner_action, _ = loaded.predict(obs, deterministic=True)
    assert planner_action.shape == action.shape
    model.export_actor(tmp_path / "actor.pt")
    alone = ActorPolicy.load(str(tmp_path / "actor.pt"))
    np.testing.assert_array_equal(alone.predict(obs, deterministic=True)[0], action)


def test_load_takes_act_with_and_actor_learning_rate(distilled, tmp_path) -> None:
    distilled.act_with = "planner"
    distilled.save(tmp_path / "m.zip")
    obs = np.array([0.5, 0.5, 0.1], dtype=np.float32)
    loaded = PSMPC.load(tmp_path / "m.zip", act_with="actor")  # a property: set through its check, not __dict__
    assert loaded.act_with == "actor"
    expected = distilled.actor.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    with pytest.raises(ValueError, match="act_with must be 'planner' or 'actor'"):
        PSMPC.load(tmp_path / "m.zip", act_with="bogus")
    # The saved optimiser state holds the old rate; the rate given to load is the one the next actor fit uses.
    faster = PSMPC.load(tmp_path / "m.zip", env="Pendulum-v1", actor_learning_rate=0.05)
    faster.learn(400, reset_num_timesteps=False)
    assert faster.actor is not None
    assert [group["lr"] for group in faster.actor.optimizer.param_groups] == [0.05]


def test_distillation_off_leaves_behaviour_identical(tiny_kwargs) -> None:
    def run(**extra) -> PSMPC:
        model = PSMPC("MlpPolicy", "Pendulum-v1", seed=3, **tiny_kwargs, **extra)
        model.learn(260)
        return model

    plain = run()
    with_unused_actor_settings = run(actor_epochs=99, label_states_per_iter=7, relabel="executed")
    for a, b in zip(plain.replay_buffer.all_transitions(), with_unused_actor_settings.replay_buffer.all_transitions()):
        np.testing.assert_array_equal(a, b)
    assert plain.actor is None and "policy.actor.optimizer" not in plain.get_parameters()
    with pytest.raises(ValueError, match="distill=True"):
        plain.act_with = "actor"
    with pytest.raises(ValueError, match="distill=False"):
        plain.export_actor("nowhere.pt")


def test_label_modes(distilled) -> None:
    states = np.random.default_rng(0).uniform(-1, 1, size=(5, 3)).astype(np.float32)
    mean_labels = distilled.policy.label_states(states, "ensemble-mean")
    member_labels = distilled.policy.label_states(states, "member")
    assert mean_labels.shape == member_labels.shape == (5, 1)
    assert (np.abs(mean_labels) <= 2.0).all()
    with pytest.raises(ValueError, match="relabel"):
        distilled.policy.label_states(states, "executed")


def test_executed_plus_member_labels_both_sources(tiny_kwargs) -> None:
    distill_kwargs: dict[str, Any] = dict(distill=True, relabel="executed+member", label_states_per_iter=4, actor_epochs=2)
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=4, **distill_kwargs, **tiny_kwargs)
    model.learn(650)  # 50 random steps, then MPC / actor episodes of 200 steps
    sizes = [len(c.states) for c in model.replay_buffer.label_chunks]
    executed = [i for i, n in enumerate(sizes) if n == 1]  # one executed planner action per step (n_envs=1)
    labelled = [i for i, n in enumerate(sizes) if n == 4]  # label_states_per_iter per actor fit
    assert len(executed) >= 200 and len(labelled) >= 2 and len(executed) + len(labelled) == len(sizes)
    data = model.replay_buffer.all_transitions()
    pairs = {(tuple(o), tuple(a)) for o, a in zip(data.obs.round(5), data.actions.round(5))}
    for i in executed[:50]:  # each executed label is the action stored for that state
        state, label = model.replay_buffer.label_chunks[i].states[0], model.replay_buffer.label_chunks[i].labels[0]
        assert (tuple(state.round(5)), tuple(label.round(5))) in pairs
    with pytest.raises(ValueError, match="relabel"):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, relabel="executed+bogus")


def test_label_max_age_keeps_only_recent_labels(tiny_kwargs) -> None:
    """label_max_age=1: the actor is fitted on labels made since its last fit, never on older planners' labels."""
    distill_kwargs: dict[str, Any] = dict(distill=True, relabel="executed+member", label_states_per_iter=4, actor_epochs=2)
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=4, label_max_age=1, **distill_kwargs, **tiny_kwargs)
    model.learn(1050)  # 50 random steps, then MPC / actor episode pairs: several actor fits
    assert model._actor_fits >= 3
    # What is held now: the chunks kept at the last fit (all made just before it) plus the executed labels of the
    # MPC episode since, all tagged with the last fit's index or later.
    assert min(c.made_at for c in model.replay_buffer.label_chunks) >= model._actor_fits - 1
    kept = sum(len(c.states) for c in model.replay_buffer.label_chunks if c.made_at == model._actor_fits - 1)
    assert kept == 200 + 4  # one MPC episode's executed actions and this fit's relabelled states
    with pytest.raises(ValueError, match="label_max_age"):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, label_max_age=0)


def test_label_from_actor_labels_the_states_the_actor_visited(tiny_kwargs) -> None:
    """label_from="actor" (DAgger): relabelled states are states of the actor's episodes; "buffer" draws from all of D'."""
    distill_kwargs: dict[str, Any] = dict(distill=True, relabel="executed+member", label_states_per_iter=4, actor_epochs=2)

    def relabelled_and_actor_states(label_from: str) -> tuple[list[tuple], set[tuple]]:
        model = PSMPC("MlpPolicy", "Pendulum-v1", seed=4, label_from=label_from, **distill_kwargs, **tiny_kwargs)
        model.learn(850)  # 50 random steps, then MPC / actor episode pairs of 200 steps: fits at 400 and 800
        planner = {tuple(c.states[0].round(5)) for c in model.replay_buffer.label_chunks if len(c.states) == 1}
        obs = model.replay_buffer.all_transitions().obs.round(5)
        actor = {tuple(o) for o in obs[model.learning_starts :]} - planner
        # The first fit (made_at 0) follows the random phase: no actor episode yet, its states come from the buffer.
        after_actor = [c for c in model.replay_buffer.label_chunks if len(c.states) == 4 and c.made_at >= 1]
        relabelled = [tuple(s) for c in after_actor for s in c.states.round(5)]
        return relabelled, actor

    relabelled, actor = relabelled_and_actor_states("actor")
    assert len(relabelled) >= 8 and all(state in actor for state in relabelled)
    relabelled, actor = relabelled_and_actor_states("buffer")
    assert not all(state in actor for state in relabelled)  # uniform over D': planner and random-phase states too
    with pytest.raises(ValueError, match="label_from"):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, label_from="planner")


def test_actor_plan_follows_the_actor_through_each_member(distilled) -> None:
    """actor_plan: the actor's action, then its action at the named member's mean next state, for H steps."""
    policy = distilled.policy
    obs = th.as_tensor(np.random.default_rng(5).uniform(-1, 1, size=(4, 3)).astype(np.float32))
    members = th.tensor([0, 1, 0, 1])
    sequence = policy.actor_plan(obs, members)
    assert sequence.shape == (4, policy.planner.horizon, 1)
    with th.no_grad():
        first = policy.actor(obs, deterministic=True)
        mean, _ = policy.ensemble.predict(obs, first)
        second = policy.actor(obs + mean[members, th.arange(4), :3], deterministic=True)
        other = policy.actor(obs + mean[1 - members, th.arange(4), :3], deterministic=True)
    th.testing.assert_close(sequence[:, 0], first)
    th.testing.assert_close(sequence[:, 1], second)
    assert not th.allclose(sequence[:, 1], other)  # the members' dynamics differ, and each row follows its own


def test_actor_plan_without_members_follows_their_average(distilled) -> None:
    policy = distilled.policy
    obs = th.as_tensor(np.random.default_rng(7).uniform(-1, 1, size=(3, 3)).astype(np.float32))
    sequence = policy.actor_plan(obs, None)
    with th.no_grad():
        first = policy.actor(obs, deterministic=True)
        mean, _ = policy.ensemble.predict(obs, first)
        second = policy.actor(obs + mean.mean(dim=0)[:, :3], deterministic=True)
    th.testing.assert_close(sequence[:, 1], second)


def test_plan_with_actor_adds_the_actors_plan_to_every_plan(distilled, monkeypatch) -> None:
    """With a one-candidate search, a reward that pays for acting as the actor makes the plan the actor's."""
    policy = distilled.policy
    obs = np.random.default_rng(8).uniform(-1, 1, size=(2, 3)).astype(np.float32)
    optimizer = policy.planner.optimizer
    for name, value in (("population_size", 1), ("num_elites", 1), ("iterations", 1)):
        monkeypatch.setattr(optimizer, name, value)
    actor = policy.actor
    monkeypatch.setattr(
        policy.planner.evaluator, "reward_fn", lambda o, a, n: -((a - actor(o, deterministic=True)) ** 2).sum(-1)
    )
    expected = actor(th.as_tensor(obs), deterministic=True).detach().numpy()
    without, _ = policy.plan(obs, deterministic=True)
    assert np.abs(without - expected).max() > 1e-2
    monkeypatch.setattr(policy, "plan_with_actor", True)
    with_actor, _ = policy.plan(obs, deterministic=True)
    np.testing.assert_allclose(with_actor, expected, atol=1e-5)
    # The relabelling plans too ("every plan"): they labelled with a planner that did not score the actor.
    for relabel in ("member", "ensemble-mean"):
        np.testing.assert_allclose(policy.label_states(obs, relabel), expected, atol=1e-5)


def test_plan_with_actor_needs_an_actor_and_survives_save_and_load(tiny_kwargs, tmp_path) -> None:
    with pytest.raises(ValueError, match="distill=True"):
        PSMPC("MlpPolicy", "Pendulum-v1", plan_with_actor=True, **tiny_kwargs)
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=1, distill=True, plan_with_actor=True, **tiny_kwargs)
    assert model.policy.plan_with_actor
    model.save(tmp_path / "m.zip")
    loaded = PSMPC.load(tmp_path / "m.zip")
    assert loaded.plan_with_actor and loaded.policy.plan_with_actor


def test_label_warm_start_actor_starts_each_labelling_plan_from_the_actor(distilled, monkeypatch) -> None:
    policy = distilled.policy
    states = np.random.default_rng(6).uniform(-1, 1, size=(5, 3)).astype(np.float32)
    starts: list[tuple[th.Tensor, th.Tensor, th.Tensor]] = []  # (obs, initial mean, members) of each plan call
    plan = policy.planner.plan

    def recording_plan(obs, init_mean, *args, **kwargs):
        starts.append((obs.clone(), init_mean.clone(), args[1].clone()))
        return plan(obs, init_mean, *args, **kwargs)

    monkeypatch.setattr(policy.planner, "plan", recording_plan)
    labels = policy.label_states(states, "member", warm_start="actor")
    assert labels.shape == (5, 1) and len(starts) == 1
    obs, init_mean, members = starts[0]
    th.testing.assert_close(init_mean, policy.actor_plan(obs, members))
    policy.label_states(states, "member")
    mid = (policy.action_low + policy.action_high) / 2
    assert th.equal(starts[1][1], mid.expand_as(starts[1][1]))  # "none": the cold start of a fresh episode
    with pytest.raises(ValueError, match="warm_start"):
        policy.label_states(states, "member", warm_start="planner")
    with pytest.raises(ValueError, match="label_warm_start"):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, label_warm_start="planner")


def test_label_warm_start_survives_save_and_load(tiny_kwargs, tmp_path) -> None:
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=1, distill=True, label_warm_start="actor", **tiny_kwargs)
    model.save(tmp_path / "m.zip")
    assert PSMPC.load(tmp_path / "m.zip").label_warm_start == "actor"


def _onnx_example():
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parent.parent / "examples" / "export_actor_onnx.py"
    spec = importlib.util.spec_from_file_location("export_actor_onnx", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_onnx_export_matches_torch(distilled, tmp_path) -> None:
    assert _onnx_example().export_onnx(distilled.actor, str(tmp_path / "actor.onnx")) < 1e-5
    # One file: the weights went to actor.onnx.data, without which a copy of actor.onnx did not load.
    assert sorted(path.name for path in tmp_path.iterdir()) == ["actor.onnx"]


def test_onnx_export_of_an_actor_with_obs_features_carries_the_features(tmp_path) -> None:
    import onnx

    arm = gym.make("sb3_psmpc/Arm7DoFReach-v0")
    actor = ActorPolicy(arm.observation_space, arm.action_space, net_arch=[32], obs_features="arm_fingertip_to_goal")
    states = np.stack([arm.reset(seed=seed)[0] for seed in range(40)]).astype(np.float32)
    actor.fit(states, np.tanh(states[:, 3:10]), epochs=2)
    assert _onnx_example().export_onnx(actor, str(tmp_path / "actor.onnx")) < 1e-5
    # The forward kinematics is in the graph (the joints' cosines), not a constant folded from the example input.
    assert {"Cos", "Sin"} <= {node.op_type for node in onnx.load(str(tmp_path / "actor.onnx")).graph.node}


def test_actor_eval_callback_logs_actor_return(tmp_path) -> None:
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_psmpc import ActorEvalCallback

    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, distill=True, actor_epochs=2, label_states_per_iter=4, **TINY)
    callback = ActorEvalCallback(make_vec_env("Pendulum-v1", seed=5), n_eval_episodes=1, eval_freq=210, verbose=0)
    model.learn(420, callback=callback)
    assert [steps for steps, _ in callback.actor_results] == [210, 420]
    assert all(np.isfinite(mean) for _, mean in callback.actor_results)
    # warn=False silences the Monitor warning of the actor's evaluation too, as SB3's own evaluation.
    import warnings

    from stable_baselines3.common.vec_env import DummyVecEnv

    no_monitor = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    quiet = ActorEvalCallback(no_monitor, n_eval_episodes=1, eval_freq=60, verbose=0, warn=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(60, callback=quiet, reset_num_timesteps=False)
    assert quiet.actor_results and not [w for w in caught if "Monitor" in str(w.message)]


def test_actor_eval_callback_evaluates_the_actor_of_another_algorithm() -> None:
    """SB3's SAC has an actor but no act_with: the callback evaluates its actor, as for any SB3 model."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_psmpc import ActorEvalCallback

    callback = ActorEvalCallback(make_vec_env("Pendulum-v1", seed=5), n_eval_episodes=1, eval_freq=30, verbose=0)
    SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, seed=0).learn(60, callback=callback)
    assert [steps for steps, _ in callback.actor_results] == [30, 60]
    assert all(np.isfinite(mean) for _, mean in callback.actor_results)


def test_a_saved_replay_buffer_resumes_distillation_with_every_label(distilled, tmp_path) -> None:
    model = distilled
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = PSMPC.load(tmp_path / "model", env="Pendulum-v1")
    assert loaded.replay_buffer.label_chunks == [] and loaded._actor_episodes_left.tolist() == [1]
    loaded.load_replay_buffer(tmp_path / "buffer")
    saved_chunks = model.replay_buffer.label_chunks
    assert [c.made_at for c in loaded.replay_buffer.label_chunks] == [c.made_at for c in saved_chunks]
    for got, want in zip(loaded.replay_buffer.label_chunks, saved_chunks):
        np.testing.assert_array_equal(got.states, want.states)
        np.testing.assert_array_equal(got.labels, want.labels)
    assert loaded._actor_fits == model._actor_fits
    # The reset env starts a new episode, still an actor one (the alternation was saved); when it ends the
    # iteration is complete, and the next actor fit adds 8 labels to the 16 of before the save.
    loaded.learn(201, reset_num_timesteps=False)
    assert loaded._actor_fits == model._actor_fits + 1
    assert sum(len(c.states) for c in loaded.replay_buffer.label_chunks) == 8 * 3


def test_an_episode_of_random_actions_is_not_the_mpc_episode() -> None:
    """Algorithm 2 runs fit, MPC episode, actor episode, fit. With learning_starts at an episode's end, the random
    episode before the first fit must not count as the MPC one (which put the actor first, untrained)."""
    kwargs = {**TINY, "learning_starts": 200}
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, distill=True, relabel="executed", actor_epochs=1, **kwargs)
    planned_at: list[int] = []
    plan = model.policy.plan

    def spy(*args, **kwargs):
        planned_at.append(model.num_timesteps)
        return plan(*args, **kwargs)

    model.policy.plan = spy  # type: ignore[method-assign]
    model.learn(600)
    # Steps 0-199 random, 200-399 the planner (MPC), 400-599 the actor.
    assert planned_at == list(range(200, 400))


class StartRecorder(gym.Wrapper):
    """Records the first observation of every episode (every reset, auto-resets included)."""

    starts: list[np.ndarray] = []

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        StartRecorder.starts.append(np.array(obs))
        return obs, info


def test_actor_eval_callback_scores_actor_and_planner_from_the_start_states_of_a_plain_eval() -> None:
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_psmpc import ActorEvalCallback

    # A plain EvalCallback's evaluation of 2 episodes on this env resets it 3 times (the last an auto-reset).
    reference_env = gym.make("Pendulum-v1")
    reference = [reference_env.reset(seed=5)[0], reference_env.reset()[0], reference_env.reset()[0]]
    StartRecorder.starts = []
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, distill=True, actor_epochs=2, label_states_per_iter=4, **TINY)
    eval_env = make_vec_env("Pendulum-v1", seed=5, wrapper_class=StartRecorder)
    callback = ActorEvalCallback(eval_env, n_eval_episodes=2, eval_freq=60, verbose=0)
    model.learn(60, callback=callback)
    assert len(StartRecorder.starts) == 6
    # The actor first, then the planner (SB3's own evaluation), each from the states a plain EvalCallback uses.
    np.testing.assert_allclose(np.array(StartRecorder.starts[:3]), np.array(reference), atol=1e-6)
    np.testing.assert_allclose(np.array(StartRecorder.starts[3:]), np.array(reference), atol=1e-6)


def test_the_random_baseline_of_distill_benchmark_starts_where_the_evaluations_start(monkeypatch) -> None:
    import pathlib
    import sys

    from stable_baselines3.common.env_util import make_vec_env

    from sb3_psmpc.compare import seeded_evaluation

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parent.parent / "benchmarks"))
    import distill

    def starts_of(run: object) -> list[np.ndarray]:
        seen: list[np.ndarray] = []
        predict = distill.UniformActions.predict

        def recording(self, obs, state=None, episode_start=None, deterministic=False):
            if episode_start is None or np.asarray(episode_start).any():
                seen.append(np.array(obs).reshape(-1))
            return predict(self, obs, state, episode_start, deterministic)

        monkeypatch.setattr(distill.UniformActions, "predict", recording)
        run()  # type: ignore[operator]
        monkeypatch.setattr(distill.UniformActions, "predict", predict)
        return seen

    seed = 3
    baseline = starts_of(lambda: distill.random_return("Pendulum-v1", episodes=3, seed=seed))
    agent = distill.UniformActions(gym.make("Pendulum-v1").action_space)
    harness = starts_of(lambda: seeded_evaluation(agent, make_vec_env("Pendulum-v1", n_envs=1), seed, 3))
    assert len(baseline) == len(harness) == 3
    np.testing.assert_allclose(np.array(baseline), np.array(harness), atol=1e-6)
    sys.modules.pop("distill", None)


def _buffer_with_episodes(lengths: list[int], buffer_size: int = 100) -> TransitionBuffer:
    """A one-env buffer holding episodes of the given lengths back to back (the last one left running); each
    observation is its step's index, so a returned state says which transition it came from."""
    buffer = TransitionBuffer(buffer_size, spaces.Box(-1e6, 1e6, (2,), np.float32), ACT, n_envs=1)
    step = 0
    for i, length in enumerate(lengths):
        for t in range(length):
            done = t == length - 1 and i < len(lengths) - 1
            obs = np.array([[step, i]], dtype=np.float32)
            buffer.add(obs, obs + 1, np.zeros((1, 2), np.float32), np.zeros(1), np.array([done]), [{}])
            step += 1
    return buffer


def test_recent_episodes_are_whole_episodes_from_the_newest_back() -> None:
    buffer = _buffer_with_episodes([3, 4, 3])  # steps 0-2, 3-6, 7-9 (running)
    episodes = buffer.recent_episodes(100)
    assert [e[:, 0].tolist() for e in episodes] == [[0, 1, 2], [3, 4, 5, 6], [7, 8, 9]]
    # Capped: the newest episode whole, then the last states of the one before.
    assert [e[:, 0].tolist() for e in buffer.recent_episodes(5)] == [[5, 6], [7, 8, 9]]
    assert [e[:, 0].tolist() for e in buffer.recent_episodes(2)] == [[8, 9]]
    with pytest.raises(ValueError, match="max_states"):
        buffer.recent_episodes(0)


def test_recent_episodes_read_a_wrapped_ring_buffer_in_time_order() -> None:
    buffer = _buffer_with_episodes([4, 3, 5], buffer_size=8)  # 12 steps in 8 rows: steps 0-3 overwritten
    episodes = buffer.recent_episodes(100)
    assert [e[:, 0].tolist() for e in episodes] == [[4, 5, 6], [7, 8, 9, 10, 11]]  # the first one's rows are gone


def test_label_episodes_walks_each_episode_with_its_own_warm_start(distilled, monkeypatch) -> None:
    """Every state of every episode is planned once, in time order, from the shifted plan of the same episode's
    previous state; finished episodes drop out of the batch, and the planning-time statistics do not move."""
    policy = distilled.policy
    rng = np.random.default_rng(1)
    episodes = [rng.uniform(-1, 1, size=(n, 3)).astype(np.float32) for n in (2, 4, 1)]
    calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    real_plan = policy.planner.plan

    def recording_plan(obs, mean, *args, **kwargs):
        result = real_plan(obs, mean, *args, **kwargs)
        calls.append((obs.cpu().numpy().copy(), mean.cpu().numpy().copy(), result.next_mean.cpu().numpy().copy()))
        return result

    monkeypatch.setattr(policy.planner, "plan", recording_plan)
    stats = (policy.plan_seconds, policy.plan_calls)
    labels = policy.label_episodes(episodes)
    assert [label.shape for label in labels] == [(2, 1), (4, 1), (1, 1)]
    assert all((np.abs(label) <= 2.0).all() for label in labels)
    assert (policy.plan_seconds, policy.plan_calls) == stats
    active_at = [[0, 1, 2], [0, 1], [1], [1]]
    assert len(calls) == 4
    for t, (obs, mean, _) in enumerate(calls):
        np.testing.assert_array_equal(obs, np.stack([episodes[i][t] for i in active_at[t]]))
        if t == 0:
            np.testing.assert_array_equal(mean, policy.planner.initial_mean(3).numpy())
            continue
        previous_rows, previous_next = active_at[t - 1], calls[t - 1][2]
        for row, i in enumerate(active_at[t]):
            shifted = policy.planner.shift(th.as_tensor(previous_next[previous_rows.index(i)][None]))[0].numpy()
            np.testing.assert_array_equal(mean[row], shifted)


def test_final_relabel_refits_the_actor_on_the_final_planners_labels_of_recent_states(tiny_kwargs, tmp_path) -> None:
    distill_kwargs = dict(distill=True, relabel="executed+member", label_states_per_iter=4, actor_epochs=3)

    def run(final_relabel_states: int) -> PSMPC:
        kwargs = dict(final_relabel_states=final_relabel_states, **distill_kwargs, **tiny_kwargs)
        model = PSMPC("MlpPolicy", "Pendulum-v1", seed=5, **kwargs)
        return model.learn(650)  # 50 random steps, MPC / actor episodes of 200 steps: the last one is 50 steps in

    plain, relabelled = run(0), run(300)
    # The relabelling comes after the last env step: the same data, one more actor fit.
    np.testing.assert_array_equal(plain.replay_buffer.all_transitions().obs, relabelled.replay_buffer.all_transitions().obs)
    assert relabelled._actor_fits == plain._actor_fits  # learn's final fit is not on the label clock
    final = relabelled.replay_buffer.label_chunks[-1]
    np.testing.assert_array_equal(final.states, relabelled.replay_buffer.all_transitions().obs[-300:])
    assert final.labels.shape == (300, 1) and (np.abs(final.labels) <= 2.0).all()

    def nll(model: PSMPC) -> float:
        obs, act = th.as_tensor(final.states), th.as_tensor(final.labels)
        assert model.actor is not None
        with th.no_grad():
            return float(-model.actor.log_prob(obs, act).mean())

    # The actor the run ended with before the refit is the plain run's; learn's refit changed it, and refits on the
    # final labels fit them. (One 3-epoch fit from an actor already near them is not enough to assert a lower NLL.)
    assert plain.actor is not None and relabelled.actor is not None
    assert any(not th.equal(a, b) for a, b in zip(plain.actor.parameters(), relabelled.actor.parameters()))
    # Nor does it leave the actor far worse on them: Adam's moments from the earlier labels, kept, took this one
    # from 0.83 to 1.36 (fresh moments: 0.84).
    assert nll(relabelled) < 1.1 * nll(plain)
    for _ in range(3):
        relabelled.refit_actor("final")
    assert nll(relabelled) < nll(plain)
    relabelled.save(tmp_path / "m.zip")
    loaded = PSMPC.load(tmp_path / "m.zip")
    assert loaded.final_relabel_states == 300
    with pytest.raises(ValueError, match="load_replay_buffer"):  # the save holds no buffer: nothing to label
        loaded.relabel_with_final_planner(10)
    # With its buffer back, a loaded model (which has no logger before learn) relabels and refits.
    relabelled.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    n_chunks = len(loaded.replay_buffer.label_chunks)
    assert np.isfinite(loaded.relabel_with_final_planner(100, fit_on="kept"))
    assert len(loaded.replay_buffer.label_chunks) == n_chunks + 1 and len(loaded.replay_buffer.label_chunks[-1].states) <= 100
    for bad in (-1, True, 2.5):  # wrong on purpose, types included
        with pytest.raises(ValueError, match="final_relabel_states"):
            PSMPC("MlpPolicy", "Pendulum-v1", distill=True, final_relabel_states=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="distill=True"):
        PSMPC("MlpPolicy", "Pendulum-v1", final_relabel_states=10)


def test_final_relabel_fit_kept_refits_on_the_final_labels_and_every_label_kept(tiny_kwargs, monkeypatch) -> None:
    fitted_sizes: list[int] = []
    original_fit = ActorPolicy.fit

    def recording_fit(self, states, labels, *args, **kwargs):  # type: ignore[no-untyped-def]
        fitted_sizes.append(len(states))
        return original_fit(self, states, labels, *args, **kwargs)

    monkeypatch.setattr(ActorPolicy, "fit", recording_fit)
    kwargs = dict(distill=True, relabel="executed+member", label_states_per_iter=4, actor_epochs=3, **tiny_kwargs)
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=5, final_relabel_states=300, final_relabel_fit="kept", **kwargs)
    model.learn(650)
    chunks = model.replay_buffer.label_chunks
    assert len(chunks) > 2 and len(chunks[-1].states) == 300
    # The last fit saw the final labels and every earlier one (label_max_age=None keeps them all).
    assert fitted_sizes[-1] == sum(len(c.states) for c in chunks) > 300
    # The same data set refitted on its newest chunk alone: the final labels only.
    model.refit_actor("final")
    assert fitted_sizes[-1] == 300
    with pytest.raises(ValueError, match="final_relabel_fit"):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, final_relabel_fit="all")
    with pytest.raises(ValueError, match="fit_on"):
        model.refit_actor("everything")
    with pytest.raises(ValueError, match="holds none"):
        PSMPC("MlpPolicy", "Pendulum-v1", distill=True, **tiny_kwargs).refit_actor()
    # Under the executed modes the newest chunk is one executed step's label: "final" must not fit on that alone.
    executed = PSMPC("MlpPolicy", "Pendulum-v1", seed=5, distill=True, relabel="executed", actor_epochs=2, **tiny_kwargs)
    executed.learn(100)
    assert len(executed.replay_buffer.label_chunks[-1].states) == 1
    with pytest.raises(ValueError, match="relabel_with_final_planner"):
        executed.refit_actor("final")
    executed.refit_actor("kept")
    # fresh=True: a newly initialised actor of the same size, features and rate, fitted on every kept label.
    warm = executed.actor
    assert warm is not None
    executed.refit_actor("kept", fresh=True)
    fresh = executed.actor
    assert fresh is not None and fresh is not warm and executed.policy.actor is fresh
    assert fresh._get_constructor_parameters() == warm._get_constructor_parameters()
    assert fitted_sizes[-1] == sum(len(c.states) for c in executed.replay_buffer.label_chunks)
    assert not th.equal(fresh.head.weight, warm.head.weight)
    assert [group["lr"] for group in fresh.optimizer.param_groups] == [executed.actor_learning_rate]


def test_final_fresh_actor_ends_learn_with_a_new_actor_fitted_on_what_the_last_fit_saw(tiny_kwargs, monkeypatch) -> None:
    fits: list[tuple[ActorPolicy, int]] = []
    original_fit = ActorPolicy.fit

    def recording_fit(self, states, labels, *args, **kwargs):  # type: ignore[no-untyped-def]
        fits.append((self, len(states)))
        return original_fit(self, states, labels, *args, **kwargs)

    monkeypatch.setattr(ActorPolicy, "fit", recording_fit)
    kwargs = dict(distill=True, relabel="executed+member", label_states_per_iter=4, actor_epochs=2, **tiny_kwargs)
    kwargs["learning_starts"] = 200
    # A random episode, an MPC episode and an actor episode: the budget ends with a fit, after which label_max_age=1
    # keeps only that fit's labels (the refit used to age them out by the advanced clock and fit on nothing).
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=3, label_max_age=1, final_fresh_actor=True, **kwargs)
    model.learn(600)
    (trained, trained_size), (last, last_size) = fits[-2], fits[-1]
    assert last is model.actor and last is not trained
    assert last._get_constructor_parameters() == trained._get_constructor_parameters()
    assert last_size == trained_size == sum(len(c.states) for c in model.replay_buffer.label_chunks) > 4
    # With a final relabelling, the fresh actor is fitted on its labels (final_relabel_fit="final": those alone).
    fits.clear()
    relabelled = PSMPC("MlpPolicy", "Pendulum-v1", seed=3, final_relabel_states=50, final_fresh_actor=True, **kwargs)
    relabelled.learn(600)
    assert fits[-1][0] is relabelled.actor and fits[-1][0] is not fits[-2][0] and fits[-1][1] == 50
    for bad in (dict(final_fresh_actor=True), dict(distill=True, final_fresh_actor="yes")):
        with pytest.raises(ValueError, match="final_fresh_actor"):
            PSMPC("MlpPolicy", "Pendulum-v1", **bad)  # type: ignore[arg-type]


def test_a_final_fresh_actor_run_in_two_learn_calls_ages_labels_as_one_call_and_logs_each_step_once(tiny_kwargs) -> None:
    # The fit learn ends with advanced the label clock: continued by a second learn, the first call's pending MPC
    # labels were one fit too old for label_max_age=1, and the next Algorithm 2 fit trained on 5 labels, not 25. That
    # fit also wrote a row of its own (one with log_interval=None, a second one at the last step otherwise).
    from conftest import PointEnv, point_reward
    from stable_baselines3.common.logger import KVWriter, Logger

    class Capture(KVWriter):
        def __init__(self) -> None:
            self.dumps: list[dict] = []

        def write(self, key_values, key_excluded, step=0) -> None:  # type: ignore[no-untyped-def]
            self.dumps.append(dict(key_values))

    kwargs: dict[str, Any] = dict(distill=True, actor_epochs=1, relabel="executed+member", label_states_per_iter=5)
    kwargs.update(label_max_age=1, final_fresh_actor=True, **{**tiny_kwargs, "learning_starts": 20})

    def run(chunks: list[int], log_interval: int | None = 1) -> list[dict]:
        model = PSMPC("MlpPolicy", PointEnv(max_steps=20), seed=0, reward_fn=point_reward, **kwargs)
        capture = Capture()
        model.set_logger(Logger(folder=None, output_formats=[capture]))
        for i, steps in enumerate(chunks):
            model.learn(steps, reset_num_timesteps=i == 0, log_interval=log_interval)
        return capture.dumps

    def algorithm2_fits(dumps: list[dict]) -> list[tuple[int, int]]:
        return [(d["time/total_timesteps"], d["train/actor_dataset_size"]) for d in dumps if "train/actor_dataset_size" in d]

    whole, chunked = run([120]), run([80, 40])
    assert algorithm2_fits(whole) == algorithm2_fits(chunked) == [(20, 5), (60, 25), (100, 25)]
    steps = [d["time/total_timesteps"] for d in whole]
    assert len(steps) == len(set(steps)) and "train/actor_final_nll" in whole[-1] and steps[-1] == 120
    assert run([60], log_interval=None) == []


def test_a_continued_learn_does_not_fit_on_the_last_calls_final_labels(tiny_kwargs) -> None:
    # Off the label clock, the final relabelling's chunk stayed young: the next learn's first fit took it with its
    # iteration's labels (label_max_age=1), which one learn of the whole budget never does.
    from conftest import PointEnv, point_reward

    def fits_of(chunks_per_call: list[int]) -> list[tuple[int, list[tuple[bool, int]]]]:
        model = PSMPC(
            "MlpPolicy",
            PointEnv(max_steps=20),
            seed=0,
            reward_fn=point_reward,
            distill=True,
            relabel="executed",
            label_max_age=1,
            final_relabel_states=30,
            actor_epochs=1,
            **{**tiny_kwargs, "learning_starts": 20},
        )
        seen: list[tuple[int, list[tuple[bool, int]]]] = []
        fit_on = model._fit_actor_on

        def recording(chunks):  # type: ignore[no-untyped-def]
            seen.append((model.num_timesteps, [(chunk.final, len(chunk.states)) for chunk in chunks]))
            return fit_on(chunks)

        model._fit_actor_on = recording  # type: ignore[method-assign]
        for i, steps in enumerate(chunks_per_call):
            model.learn(steps, reset_num_timesteps=i == 0)
        return seen

    def algorithm2_fits(fits: list[tuple[int, list[tuple[bool, int]]]]) -> list[tuple[int, list[tuple[bool, int]]]]:
        return [(step, chunks) for step, chunks in fits if chunks != [(True, 30)]]  # not the final fits themselves

    whole, continued = algorithm2_fits(fits_of([200])), algorithm2_fits(fits_of([100, 100]))
    assert continued == whole and len(whole) >= 3


def test_the_benchmarks_refit_again_starts_each_refit_from_the_actor_before_the_relabelling(tiny_kwargs, monkeypatch) -> None:
    # refit_saved.py and final_relabel.py compare refits of one relabelling; each must start where the first did.
    import pathlib
    import sys

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parent.parent / "benchmarks"))
    import distill

    kwargs = dict(distill=True, relabel="executed+member", label_states_per_iter=4, actor_epochs=3, **tiny_kwargs)
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=6, **kwargs)
    model.learn(450)
    assert model.actor is not None
    weights_before = {k: v.clone() for k, v in model.actor.state_dict().items()}
    chunks_before, fits_before = list(model.replay_buffer.label_chunks), model._actor_fits
    refit = distill.refit_again(model)
    model.relabel_with_final_planner(200, fit_on="final")
    final_labels = model.replay_buffer.label_chunks[-1]
    assert any(not th.equal(weights_before[k], v) for k, v in model.actor.state_dict().items())
    model.replay_buffer.label_chunks.append(final_labels)  # what a second refit must not see
    model._actor_fits += 5

    seen: list[tuple[dict[str, th.Tensor], int]] = []
    original_fit = ActorPolicy.fit

    def recording_fit(self, states, labels, *args, **fit_kwargs):  # type: ignore[no-untyped-def]
        seen.append(({k: v.clone() for k, v in self.state_dict().items()}, len(states)))
        return original_fit(self, states, labels, *args, **fit_kwargs)

    monkeypatch.setattr(ActorPolicy, "fit", recording_fit)
    refit(final_labels, "kept")
    start_weights, n_states = seen[-1]
    for key, value in weights_before.items():
        assert th.equal(start_weights[key], value), key
    assert model.replay_buffer.label_chunks == chunks_before + [final_labels]
    assert n_states == sum(len(c.states) for c in chunks_before) + len(final_labels.states)
    assert model._actor_fits == fits_before + 1
    sys.modules.pop("distill", None)


@pytest.mark.parametrize("offset, scale", [(3e6, 1.0), (1.0, 1e-5)], ids=["far-from-0", "nearly-constant"])
def test_actor_numpy_predict_matches_torch_for_an_input_far_from_its_mean(offset: float, scale: float) -> None:
    # The NumPy path folded the normaliser into layer 0, whose two terms cancel in float32 when |mean / std| is
    # large: 0.17 off torch (over an action range of 4) at 3e6, 7e-3 for a nearly constant dim.
    th.manual_seed(0)
    actor = ActorPolicy(
        spaces.Box(-np.inf, np.inf, (3,), np.float32), spaces.Box(-2.0, 2.0, (2,), np.float32), net_arch=[32, 32]
    )
    z = np.random.default_rng(0).standard_normal((500, 3))
    states = (offset + scale * z).astype(np.float32)
    actor.fit(states, np.tanh(z[:, :2]).astype(np.float32), epochs=20, batch_size=64)
    fast, _ = actor.predict(states, deterministic=True)
    with th.no_grad():
        reference = actor(th.as_tensor(states), deterministic=True).numpy()
    assert np.abs(fast - reference).max() < 1e-5


def test_actor_numpy_predict_follows_replaced_weights_and_takes_reversed_observations() -> None:
    box = spaces.Box(-5.0, 5.0, (3,), np.float32)
    action_box = spaces.Box(np.array([0.0, -3.0], np.float32), np.array([1.0, 5.0], np.float32))
    th.manual_seed(0)
    states = np.random.default_rng(0).uniform(-2, 2, (50, 3)).astype(np.float32)
    actor = ActorPolicy(box, action_box, net_arch=[16])
    actor.predict(states, deterministic=True)  # the NumPy weights are cached
    # load_state_dict(assign=True) replaces the tensors: the cache, keyed on the old ones, kept their actions.
    actor.load_state_dict(ActorPolicy(box, action_box, net_arch=[16]).state_dict(), assign=True)
    with th.no_grad():
        reference = actor(th.as_tensor(states)).numpy()
    assert np.abs(actor.predict(states, deterministic=True)[0] - reference).max() < 1e-5
    # A torch feature function on a reversed (negative-stride) view failed in th.from_numpy.
    featured = ActorPolicy(box, action_box, net_arch=[16], obs_features=lambda obs: (obs[:, 1:2] - obs[:, :1]).abs())
    featured.fit(states, np.tile([[0.5, 1.0]], (50, 1)).astype(np.float32), epochs=1)
    reversed_actions = featured.predict(states[::-1], deterministic=True)[0]
    assert np.allclose(reversed_actions, featured.predict(states[::-1].copy(), deterministic=True)[0])


def test_label_from_buffer_does_not_label_the_pending_actor_states_of_a_loaded_buffer(tmp_path) -> None:
    # A buffer saved by a label_from="actor" run mid-iteration holds its pending actor states; a model loaded with
    # label_from="buffer" labelled those alone (the choice went by whether there were any).
    kwargs: dict[str, Any] = dict(distill=True, relabel="executed+member", label_states_per_iter=6, actor_epochs=2)
    model = PSMPC("MlpPolicy", "Pendulum-v1", seed=0, label_from="actor", **kwargs, **{**TINY, "learning_starts": 50})
    model.learn(300)  # fit at 50, MPC to 200, an actor episode under way
    pending = {tuple(state.round(6)) for chunk in model.replay_buffer.actor_states for state in chunk}
    assert len(pending) > 50
    model.save(tmp_path / "m.zip")
    model.save_replay_buffer(tmp_path / "b.pkl")
    loaded = PSMPC.load(tmp_path / "m.zip", env="Pendulum-v1", label_from="buffer")
    loaded.load_replay_buffer(tmp_path / "b.pkl")
    states = loaded._states_to_label(np.random.default_rng(0))
    assert np.array_equal(states, loaded.replay_buffer.sample_states(6, np.random.default_rng(0)))  # drawn from D'
    assert sum(tuple(state.round(6)) in pending for state in states) < 6


def test_a_refused_actor_fit_leaves_the_actor_as_it_was() -> None:
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    actor = ActorPolicy(OBS, ACT, net_arch=[16])
    states = rng.uniform(-2, 2, size=(64, 3)).astype(np.float32)
    actor.fit(states, known_controller(states), epochs=2, batch_size=16)
    before = {key: value.clone() for key, value in actor.state_dict().items()}
    bad_states, bad_labels = states.copy(), known_controller(states)
    bad_states[5, 1] = np.inf  # made the normaliser, then every action, NaN
    bad_labels[60, 0] = np.nan  # in the last minibatch: torch's Normal raised after earlier steps moved the weights
    for fit_states, fit_labels, match in (
        (bad_states, known_controller(states), r"states at rows \[5\]"),
        (states, bad_labels, r"labels at rows \[60\]"),
    ):
        with pytest.raises(ValueError, match=rf"NaN or inf in the actor's {match}"):
            actor.fit(fit_states, fit_labels, epochs=1, batch_size=16)
        for key, value in actor.state_dict().items():
            assert th.equal(value, before[key]), key


def test_log_prob_takes_what_fit_takes_and_one_observation_of_one_dim() -> None:
    actor = ActorPolicy(OBS, ACT, net_arch=[16])
    obs = np.array([[0.5, -0.2, 0.1], [0.0, 1.0, -1.0]])
    action = np.array([[0.3, -1.0], [1.5, 0.0]], dtype=np.float32)
    reference = actor.log_prob(th.as_tensor(obs, dtype=th.float32), th.as_tensor(action))
    # float64 and NumPy observations failed in the first matmul.
    th.testing.assert_close(actor.log_prob(th.as_tensor(obs), th.as_tensor(action)), reference)
    th.testing.assert_close(actor.log_prob(obs, action), reference)  # type: ignore[arg-type]
    one_dim = ActorPolicy(spaces.Box(-1.0, 1.0, (1,), np.float32), spaces.Box(-1.0, 1.0, (1,), np.float32), net_arch=[8])
    one = one_dim.log_prob(th.tensor([0.2]), th.tensor([0.5]))  # refused: "(N, 1) observations (or one of shape (1,))"
    th.testing.assert_close(one, one_dim.log_prob(th.tensor([[0.2]]), th.tensor([[0.5]]))[0])


@pytest.mark.parametrize(
    "action_space", [spaces.Box(-np.inf, np.inf, (2,), np.float32), spaces.Box(-1.0, 1.0, (2, 2), np.float32)]
)
def test_the_actor_refuses_an_unbounded_or_multidimensional_action_box(action_space: spaces.Box) -> None:
    # The unbounded Box gave NaN actions, the (2, 2) one a broadcasting error at predict.
    with pytest.raises(ValueError, match="The actor needs a bounded 1-D action Box"):
        ActorPolicy(OBS, action_space)


def test_an_actor_saves_to_and_exports_into_a_file_object(distilled, tmp_path, monkeypatch) -> None:
    import io

    monkeypatch.chdir(tmp_path)
    obs = np.array([0.5, 0.5, 0.1], dtype=np.float32)
    stream = io.BytesIO()
    distilled.export_actor(stream)  # wrote a file named "<_io.BytesIO object at ...>"
    assert list(tmp_path.iterdir()) == []
    stream.seek(0)
    alone = ActorPolicy.load(stream)
    np.testing.assert_array_equal(
        alone.predict(obs, deterministic=True)[0], distilled.actor.predict(obs, deterministic=True)[0]
    )


def test_final_fresh_actor_without_labels_warns_and_keeps_the_loaded_actor(distilled, tmp_path) -> None:
    distilled.save(tmp_path / "model")
    loaded = PSMPC.load(tmp_path / "model", env="Pendulum-v1", final_fresh_actor=True)  # no replay buffer: D' is empty
    actor = loaded.actor
    assert actor is not None
    before = {key: value.clone() for key, value in actor.state_dict().items()}
    with pytest.warns(UserWarning, match="final_fresh_actor: D' holds no labels"):
        loaded.learn(100, reset_num_timesteps=False)  # ends before its first actor fit; it raised after the budget
    assert loaded.num_timesteps == distilled.num_timesteps + 100
    for key, value in actor.state_dict().items():
        assert th.equal(value, before[key]), key


def test_the_mpc_and_the_actor_episodes_returns_are_logged_apart(tiny_kwargs) -> None:
    """With distill=True SB3's rollout/ep_rew_mean averages the random, MPC and actor episodes together: read as
    the planner's training return, it was not."""
    from conftest import PointEnv, point_reward
    from stable_baselines3.common.logger import KVWriter, Logger

    class Capture(KVWriter):
        def __init__(self) -> None:
            self.dumps: list[dict] = []

        def write(self, key_values, key_excluded, step=0) -> None:  # type: ignore[no-untyped-def]
            self.dumps.append(dict(key_values))

    class Returns(gym.Wrapper):
        def __init__(self, env: gym.Env) -> None:
            super().__init__(env)
            self.returns: list[float] = []
            self.running = 0.0

        def step(self, action):  # type: ignore[no-untyped-def]
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.running += float(reward)
            if terminated or truncated:
                self.returns.append(self.running)
                self.running = 0.0
            return obs, reward, terminated, truncated, info

    env = Returns(PointEnv(max_steps=20))
    kwargs = {**tiny_kwargs, "learning_starts": 20}
    model = PSMPC("MlpPolicy", env, seed=0, reward_fn=point_reward, distill=True, actor_epochs=1, **kwargs)
    capture = Capture()
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(140)  # episodes: random, then MPC and actor in turn
    assert len(env.returns) == 7
    last = capture.dumps[-1]
    assert last["rollout/mpc_ep_rew_mean"] == pytest.approx(np.mean(env.returns[1::2]), rel=1e-5)
    assert last["rollout/actor_ep_rew_mean"] == pytest.approx(np.mean(env.returns[2::2]), rel=1e-5)
    assert last["rollout/ep_rew_mean"] == pytest.approx(np.mean(env.returns), rel=1e-5)  # SB3's: all of them
    plain = PSMPC("MlpPolicy", PointEnv(max_steps=20), seed=0, reward_fn=point_reward, **kwargs)
    plain_capture = Capture()
    plain.set_logger(Logger(folder=None, output_formats=[plain_capture]))
    plain.learn(60)
    assert not any(key.endswith(("mpc_ep_rew_mean", "actor_ep_rew_mean")) for d in plain_capture.dumps for key in d)
