"""Fast checks of the speed paths of issue #4: bf16 rollouts, many envs per call, the benchmark entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch as th

from sb3_psmpc.benchmark import PlannerConfig, _record_model_calls, main, make_ensemble, with_realistic_deltas
from sb3_psmpc.dynamics import ProbabilisticEnsemble
from sb3_psmpc.planning import CEMOptimizer, Planner, TrajectoryEvaluator, auto_planning_dtype, cpu_has_native_bf16
from sb3_psmpc.rewards import half_cheetah_reward

OBS, ACT = 17, 6


def small_ensemble(seed: int = 0) -> ProbabilisticEnsemble:
    cfg = PlannerConfig("test", ensemble_size=3, hidden_sizes=(64, 64))
    # Deltas of a fitted model's size, so that returns depend on the model and the bf16 check has teeth.
    return with_realistic_deltas(make_ensemble(cfg, seed), seed=seed)


@pytest.mark.parametrize("propagation", ["tsinf", "ts1", "expectation", "fixed"])
def test_bf16_returns_agree_with_fp32(propagation: str) -> None:
    # bf16 keeps 8 mantissa bits (relative rounding 2^-9 ~ 0.2% per value), products accumulate in fp32
    # (oneDNN), and the reward terms are computed in fp32 on fp32 states. Over 8 steps the errors of the
    # state compound; measured errors on this setup are 0.1-0.6% (seeds 0-4), so 2% leaves room without
    # letting a wrong cast (e.g. bf16 states or returns, ~1e-2 per step accumulating) pass.
    ens = small_ensemble()
    gen = th.Generator().manual_seed(0)
    obs = th.randn(2, OBS, generator=gen)
    cand = th.rand(2, 64, 8, ACT, generator=gen) * 2 - 1
    members = th.tensor([0, 2]) if propagation == "fixed" else None
    returns = {}
    for dtype in (th.float32, th.bfloat16):
        ev = TrajectoryEvaluator(ens, half_cheetah_reward, None, 6, "tsinf" if propagation == "fixed" else propagation, dtype)
        with th.inference_mode():
            returns[dtype] = ev.evaluate(obs, cand, members, th.Generator().manual_seed(1))
    ref, low = returns[th.float32], returns[th.bfloat16]
    assert low.dtype == th.float32
    rel = float((low - ref).norm() / ref.norm())
    assert rel < 0.02, rel
    # What CEM uses is the ranking: most of the top-10 candidates must be the same.
    for e in range(2):
        top_ref, top_low = set(ref[e].topk(10).indices.tolist()), set(low[e].topk(10).indices.tolist())
        assert len(top_ref & top_low) >= 7


def test_auto_dtype_is_bf16_only_on_a_cpu_with_native_bf16() -> None:
    native = th.cpu._is_amx_tile_supported() or th.cpu._is_avx512_bf16_supported()
    assert cpu_has_native_bf16() == native
    assert auto_planning_dtype(th.device("cpu")) == (th.bfloat16 if native else th.float32)
    assert auto_planning_dtype(th.device("cuda")) == th.float32  # bf16 on GPUs was never measured
    ens = small_ensemble()
    auto = TrajectoryEvaluator(ens, half_cheetah_reward, None, 6, "tsinf", None)
    fp32 = TrajectoryEvaluator(ens, half_cheetah_reward, None, 6, "tsinf", th.float32)
    assert auto.prepare_weights(None, th.device("cpu")).dtype == auto_planning_dtype(th.device("cpu"))
    assert fp32.prepare_weights(None, th.device("cpu")).dtype == th.float32


def test_psmpc_plans_in_auto_dtype_unless_told_otherwise(tmp_path: Path) -> None:
    import gymnasium as gym

    from sb3_psmpc import PSMPC

    small: dict[str, Any] = {"horizon": 3, "population_size": 8, "num_elites": 2, "cem_iterations": 1, "num_particles": 5}
    default = PSMPC("MlpPolicy", gym.make("Pendulum-v1"), **small)
    assert default.planning_dtype == "auto"
    assert default.policy.evaluator.prepare_weights(None, th.device("cpu")).dtype == auto_planning_dtype(th.device("cpu"))
    fp32 = PSMPC("MlpPolicy", gym.make("Pendulum-v1"), planning_dtype="float32", **small)
    assert fp32.policy.evaluator.prepare_weights(None, th.device("cpu")).dtype == th.float32
    with pytest.raises(ValueError, match="planning_dtype"):
        PSMPC("MlpPolicy", gym.make("Pendulum-v1"), planning_dtype="float16", **small)
    default.save(tmp_path / "auto.zip")
    forced = PSMPC.load(tmp_path / "auto.zip", planning_dtype="float32")  # load's kwargs override saved attributes
    assert forced.policy.evaluator.prepare_weights(None, th.device("cpu")).dtype == th.float32


@pytest.mark.parametrize("native", [False, True])
def test_forced_bf16_on_a_cpu_without_native_bf16_warns(native: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    import warnings

    import gymnasium as gym

    from sb3_psmpc import PSMPC, psmpc

    monkeypatch.setattr(psmpc, "cpu_has_native_bf16", lambda: native)
    small: dict[str, Any] = {"horizon": 3, "population_size": 8, "num_elites": 2, "cem_iterations": 1, "num_particles": 5}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        PSMPC("MlpPolicy", gym.make("Pendulum-v1"), planning_dtype="bfloat16", **small)
        PSMPC("MlpPolicy", gym.make("Pendulum-v1"), planning_dtype="float32", **small)
    emulated = [w for w in caught if "without native bf16" in str(w.message)]
    assert len(emulated) == (0 if native else 1)


@pytest.mark.parametrize("propagation", ["tsinf", "ts1", "expectation", "fixed"])
def test_many_envs_shapes_and_per_env_equivalence(propagation: str) -> None:
    ens = small_ensemble()
    n_envs, n_cand, horizon = 3, 8, 4
    gen = th.Generator().manual_seed(0)
    obs = th.randn(n_envs, OBS, generator=gen)
    cand = th.rand(n_envs, n_cand, horizon, ACT, generator=gen) * 2 - 1
    members = th.tensor([2, 0, 1]) if propagation == "fixed" else None
    ev = TrajectoryEvaluator(ens, half_cheetah_reward, None, 3, "tsinf" if propagation == "fixed" else propagation)
    with th.inference_mode():
        batched = ev.evaluate(obs, cand, members, th.Generator().manual_seed(1))
    assert batched.shape == (n_envs, n_cand)
    assert ev.model_evaluations > 0
    if propagation in ("expectation",):
        # Deterministic: each env alone must give the same returns as in the batch (rows must not mix envs).
        for e in range(n_envs):
            with th.inference_mode():
                alone = ev.evaluate(obs[e : e + 1], cand[e : e + 1])
            th.testing.assert_close(alone[0], batched[e], rtol=1e-5, atol=1e-5)
    planner = Planner(ev, CEMOptimizer(16, 4, 2), -th.ones(ACT), th.ones(ACT), horizon)
    result = planner.plan(obs, planner.initial_mean(n_envs), None, members, th.Generator().manual_seed(2))
    assert result.solution.shape == (n_envs, horizon, ACT)
    assert bool(th.isfinite(result.solution).all())


def test_fixed_member_no_noise_matches_member_alone_per_env() -> None:
    # The Thompson path with several envs: env e's rows must go through member members[e] only.
    ens = small_ensemble()
    with th.no_grad():
        ens.max_logvar.fill_(-30.0)
        ens.min_logvar.fill_(-40.0)  # noise ~1e-7: the rollout is the members' means
    obs = th.randn(3, OBS)
    cand = th.rand(3, 4, 3, ACT) * 2 - 1
    members = th.tensor([1, 0, 2])
    ev = TrajectoryEvaluator(ens, half_cheetah_reward, None, 3, "tsinf")
    with th.inference_mode():
        batched = ev.evaluate(obs, cand, members)
        for e in range(3):
            alone = ev.evaluate(obs[e : e + 1], cand[e : e + 1], members[e : e + 1])
            th.testing.assert_close(alone[0], batched[e], rtol=1e-4, atol=1e-4)


def test_benchmark_planner_entry_point_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "planner.json"
    cmd = [sys.executable, "-m", "sb3_psmpc.benchmark", "planner", "--tiny", "--threads", "1"]
    cmd += ["--dtype", "float32", "bfloat16"]
    proc = subprocess.run(cmd + ["--json", str(out)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "% of fp32 roofline" in proc.stdout
    rows = json.loads(out.read_text())["planner"]
    assert [r["dtype"] for r in rows] == ["float32", "bfloat16"]
    for r in rows:
        assert r["plan_s"] > 0 and r["evals_per_s"] > 0 and 0 < r["fraction_of_float32_roofline"]
        assert r["peak_mem_mib"] >= 0 and r["peak_mem_method"]
    assert "accuracy_rel_error" in rows[1]


def test_benchmark_times_fp32_and_the_default_dtype_by_default() -> None:
    default = str(auto_planning_dtype(th.device("cpu"))).removeprefix("torch.")
    rows = main(["planner", "--tiny", "--repeats", "1", "--warmup", "1"])["planner"]
    assert [r["dtype"] for r in rows] == list(dict.fromkeys(["float32", default]))
    assert [r["dtype"] for r in rows if r["is_default_dtype"]] == [default]


def test_benchmark_n_envs_and_refit_write_json(tmp_path: Path) -> None:
    out = tmp_path / "n_envs.json"
    args = ["planner", "--tiny", "--dtype", "float32", "--n-envs", "1", "2", "--repeats", "2", "--warmup", "1"]
    result = main([*args, "--json", str(out)])
    assert [r["n_envs"] for r in result["planner"]] == [1, 2]
    assert json.loads(out.read_text())["planner"][1]["plan_s_per_env"] > 0
    refit = main(["refit", "--tiny", "--json", str(tmp_path / "refit.json")])["refit"]
    assert refit["epochs_run_batched"] == refit["epochs"] and refit["epochs_run_loop"] == [refit["epochs"]] * 5
    assert refit["speedup"] > 0


@pytest.mark.parametrize("learn_reward", [False, True])
def test_first_step_predicts_each_candidate_once_and_matches_a_plain_rollout(learn_reward: bool) -> None:
    """At t = 0 all particles of a candidate share their input: one model row per candidate, same returns as a
    particle-by-particle rollout through ``predict`` with the evaluator's noise."""
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(3, 2, ensemble_size=3, hidden_sizes=(16, 16), learn_reward=learn_reward)
    n_envs, n_cand, horizon, n_part = 2, 5, 3, 6
    obs, cand = th.randn(n_envs, 3), th.rand(n_envs, n_cand, horizon, 2) * 2 - 1
    members = th.tensor([2, 0])
    reward = None if learn_reward else (lambda o, a, n: -(n**2).sum(-1) - 0.1 * (a**2).sum(-1))
    ev = TrajectoryEvaluator(ens, reward, None, n_part, "tsinf", th.float32)
    results: list[th.Tensor] = []
    shapes = _record_model_calls(ens, lambda: results.append(ev.evaluate(obs, cand, members, th.Generator().manual_seed(1))))
    (got,) = results
    assert shapes == [(n_envs, n_cand, 5)] + [(n_envs, n_cand * n_part, 5)] * (horizon - 1)

    gen = th.Generator().manual_seed(1)
    state = obs[:, None].expand(n_envs, n_cand * n_part, 3).clone()
    returns = th.zeros(n_envs, n_cand * n_part)
    with th.no_grad():
        for t in range(horizon):
            act = cand[:, :, t].repeat_interleave(n_part, dim=1)
            mean, logvar = ens.predict(state.reshape(-1, 3), act.reshape(-1, 2))
            mean = mean.view(3, n_envs, -1, mean.shape[-1])[members, th.arange(n_envs)]
            logvar = logvar.view(3, n_envs, -1, logvar.shape[-1])[members, th.arange(n_envs)]
            noise = th.randn(n_envs, n_cand * n_part, 3, generator=gen)
            nxt = state + mean[..., :3] + logvar[..., :3].mul(0.5).exp() * noise
            if learn_reward:
                returns += mean[..., 3]
            else:
                assert reward is not None
                returns += reward(state.reshape(-1, 3), act.reshape(-1, 2), nxt.reshape(-1, 3)).view(n_envs, -1)
            state = nxt
    th.testing.assert_close(got, returns.view(n_envs, n_cand, n_part).mean(-1), rtol=1e-4, atol=1e-5)


def test_benchmark_configs_time_the_optimizer_they_name() -> None:
    from sb3_psmpc.benchmark import PLANNER_CONFIGS, build_planner
    from sb3_psmpc.planning import CEMOptimizer, ICEMOptimizer

    tiny_icem = PlannerConfig("tiny-icem", ensemble_size=2, hidden_sizes=(8,), population_size=16, num_elites=4,
                              iterations=2, horizon=4, num_particles=2, optimizer="icem")  # fmt: skip
    planner = build_planner(tiny_icem, make_ensemble(tiny_icem), th.float32)
    assert isinstance(planner.optimizer, ICEMOptimizer)
    result = planner.plan(th.zeros(1, tiny_icem.obs_dim), planner.initial_mean(1))
    assert result.solution.shape == (1, 4, tiny_icem.act_dim) and bool(result.solution.isfinite().all())
    assert PLANNER_CONFIGS["yaml-halfcheetah-icem"].optimizer == "icem"
    assert PLANNER_CONFIGS["yaml-halfcheetah"].optimizer == "cem"
    yaml = PLANNER_CONFIGS["yaml-halfcheetah"]
    assert isinstance(build_planner(yaml, make_ensemble(yaml), th.float32).optimizer, CEMOptimizer)


@pytest.mark.parametrize("propagation", ["tsinf", "expectation", "fixed"])
def test_model_evaluations_count_the_rows_the_model_computes(propagation: str) -> None:
    """The planner benchmark divides evaluations by time for the planner and for its roofline: both must count the
    same thing, the rows each model call computes (the first step predicts each candidate once)."""
    from sb3_psmpc.benchmark import _record_model_calls

    ens = small_ensemble()
    n_envs, n_cand, horizon, particles = 2, 6, 4, 6
    gen = th.Generator().manual_seed(0)
    obs = th.randn(n_envs, OBS, generator=gen)
    cand = th.rand(n_envs, n_cand, horizon, ACT, generator=gen) * 2 - 1
    members = th.tensor([1, 0]) if propagation == "fixed" else None
    ev = TrajectoryEvaluator(ens, half_cheetah_reward, None, particles, "tsinf" if propagation == "fixed" else propagation)
    with th.inference_mode():
        shapes = _record_model_calls(ens, lambda: ev.evaluate(obs, cand, members, th.Generator().manual_seed(1)))
    computed = sum(shape[0] * shape[1] for shape in shapes)
    assert ev.model_evaluations == computed
    if propagation == "fixed":
        # One member per env: all 6 particles of a candidate share its first input, so step 0 computes 2 x 6 rows.
        assert computed == n_envs * n_cand + (horizon - 1) * n_envs * n_cand * particles
