"""The comparison harness on a tiny budget: CSV, markdown summary and PNG come out, for each algorithm."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from sb3_psmpc.compare import RunSpec, main, read_csv, run_many, run_one, summarize

TINY = {
    "horizon": 4,
    "population_size": 16,
    "num_elites": 4,
    "cem_iterations": 1,
    "model_epochs": 2,
    "learning_starts": 20,
    "ensemble_size": 2,
    "num_particles": 2,
    "policy_kwargs": {"net_arch": [16]},
}


def test_harness_writes_csv_summary_and_plot(tmp_path) -> None:
    out = tmp_path / "cmp"
    main(
        [
            "--algos",
            "psmpc",
            "mpc",
            "sac",
            "psmpc-actor",
            "--envs",
            "Pendulum-v1",
            "--seeds",
            "0",
            "--budget",
            "60",
            "--eval-freq",
            "30",
            "--n-eval-episodes",
            "1",
            "--workers",
            "1",
            "--overrides",
            json.dumps(TINY),
            "--out",
            str(out),
        ]
    )
    rows = read_csv(str(out / "results.csv"))
    algos = {r.algo for r in rows}
    assert algos == {"psmpc", "mpc", "sac", "psmpc-actor", "psmpc-actor/planner"}
    assert {r.timesteps for r in rows if r.algo == "psmpc"} == {30, 60}
    assert all(r.train_seconds >= 0 for r in rows)
    summary = (out / "summary.md").read_text()
    assert "| Pendulum-v1 | sac | 60 |" in summary
    assert os.path.getsize(out / "curves.png") > 1000
    progress = (out / "progress.csv").read_text().splitlines()
    assert len(progress) == 1 + len(rows)  # a header and each evaluation, as it was made
    same = ["--budget", "60", "--eval-freq", "30", "--n-eval-episodes", "1", "--workers", "1", "--out", str(out)]
    same += ["--overrides", json.dumps(TINY)]
    main(["--algos", "sac", "--envs", "Pendulum-v1", "--seeds", "0", "1", *same])
    # A second sweep into the same folder keeps the first one's runs (it rewrote results.csv with its own alone, and
    # deleted progress.csv) and runs only what is new: SAC's seed 1.
    resumed = read_csv(str(out / "results.csv"))
    assert [r for r in resumed if r.seed == 0] == rows  # the first sweep's, as they were
    assert {(r.algo, r.seed) for r in resumed if r.seed == 1} == {("sac", 1)}
    assert len((out / "progress.csv").read_text().splitlines()) == 1 + len(resumed)
    assert "| Pendulum-v1 | psmpc | 60 |" in (out / "summary.md").read_text()
    with pytest.raises(SystemExit):  # other settings: its runs would be summarised with the folder's
        main(["--algos", "sac", "--envs", "Pendulum-v1", "--seeds", "2", "--budget", "30", *same[2:]])


@pytest.mark.parametrize(
    "args,message",
    [
        (["--budget", "0"], "--budget must be >= 1"),
        (["--eval-freq", "0"], "--eval-freq must be >= 1"),
        (["--n-eval-episodes", "0"], "--n-eval-episodes must be >= 1"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--overrides", "[1, 2]"], "--overrides must be a JSON object"),
    ],
)
def test_the_harness_refuses_bad_arguments_by_name(args, message, capsys) -> None:
    with pytest.raises(SystemExit):
        main(args)
    assert message in capsys.readouterr().err


def test_the_benchmark_refuses_bad_arguments_by_name(capsys) -> None:
    from sb3_psmpc.benchmark import main as benchmark_main

    for args, message in (
        (["planner", "--tiny", "--repeats", "0"], "--repeats must be >= 1"),
        (["planner", "--tiny", "--n-envs", "0"], "--n-envs must be >= 1"),
        (["refit", "--tiny", "--threads", "0"], "--threads must be >= 1"),
        (["refit", "--tiny", "--transitions", "0"], "--transitions must be >= 2"),
        # Both were set aside without a word: --configs by --tiny's single row, --transitions capped at 300.
        (["planner", "--tiny", "--configs", "pets-halfcheetah"], "pass --tiny or --configs, not both"),
        (["refit", "--tiny", "--transitions", "1000"], "--tiny fits at most 300 transitions"),
    ):
        with pytest.raises(SystemExit):
            benchmark_main(args)
        assert message in capsys.readouterr().err


def test_ray_path_with_a_local_cluster(tmp_path) -> None:
    ray = pytest.importorskip("ray")
    specs = [RunSpec("psmpc", "Pendulum-v1", seed, 40, 40, 1, TINY) for seed in (0, 1)]
    try:
        rows = run_many(specs, workers=2, csv_path=str(tmp_path / "r.csv"), ray_address="local")
    finally:
        ray.shutdown()
    assert sorted(r.seed for r in rows) == [0, 1]
    assert "| Pendulum-v1 | psmpc | 40 |" in summarize(rows)


def test_each_runs_tensorboard_folder_is_named_after_the_run(tmp_path) -> None:
    pytest.importorskip("tensorboard")
    run_one(RunSpec("psmpc", "Pendulum-v1", 0, 60, 60, 1, TINY, log_dir=str(tmp_path)))
    run_one(RunSpec("sac", "Pendulum-v1", 3, 60, 60, 1, {"learning_starts": 10}, log_dir=str(tmp_path)))
    folders = sorted(path.name for path in tmp_path.iterdir() if path.is_dir())
    assert folders == ["psmpc_Pendulum-v1_0_1", "sac_Pendulum-v1_3_1"]  # PSMPC_1 and SAC_1 before
    assert (tmp_path / "psmpc_Pendulum-v1_0.zip").is_file()
    # Each evaluation at its own step: SAC's mid-run one appeared at its next log dump's step, and the one at the
    # budget (after learn returned) not at all.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    sac_rows = run_one(RunSpec("sac", "Pendulum-v1", 4, 60, 30, 1, {"learning_starts": 10}, log_dir=str(tmp_path)))
    events = EventAccumulator(str(tmp_path / "sac_Pendulum-v1_4_1"))
    events.Reload()
    logged = [(event.step, round(event.value, 3)) for event in events.Scalars("eval/mean_reward")]
    assert logged == [(row.timesteps, round(row.eval_mean, 3)) for row in sac_rows] and [s for s, _ in logged] == [30, 60]


def test_deterministic_episode_resets_the_plan_and_sums_reward_parts() -> None:
    import gymnasium as gym

    from sb3_psmpc.compare import deterministic_episode

    class Recorder:
        def __init__(self) -> None:
            self.starts: list[bool] = []

        def predict(self, obs, state=None, episode_start=None, deterministic=False):
            assert deterministic
            self.starts.append(bool(episode_start[0]))
            return np.full(2, 0.1, dtype=np.float32), state

    env = gym.make("Reacher-v5")
    env.reset(seed=0)
    model = Recorder()
    first, second = deterministic_episode(model, env), deterministic_episode(model, env)
    assert first.steps == second.steps == 50
    assert model.starts == ([True] + [False] * 49) * 2  # each episode starts with a fresh plan
    for episode in (first, second):
        assert set(episode.reward_parts) == {"reward_dist", "reward_ctrl"}
        assert sum(episode.reward_parts.values()) == pytest.approx(episode.episode_return, rel=1e-6)
        assert "reward_dist" in episode.last_info


def test_read_earlier_results_keeps_a_cut_short_calls_runs(tmp_path) -> None:
    from sb3_psmpc.compare import EvalRow, read_earlier_results, write_csv

    finished = EvalRow("psmpc", "Pendulum-v1", 0, 2000, 10.0, -150.0, 5.0)
    stale_half = EvalRow("psmpc", "Pendulum-v1", 1, 1000, 5.0, -1000.0, 5.0)
    stale = EvalRow("psmpc", "Pendulum-v1", 1, 2000, 10.0, -900.0, 5.0)
    rerun = EvalRow("psmpc", "Pendulum-v1", 1, 2000, 12.0, -160.0, 4.0)  # the same seed again, one evaluation only
    cut_short = EvalRow("sac", "Pendulum-v1", 0, 1000, 3.0, -1200.0, 50.0)
    write_csv([finished, stale_half, stale], str(tmp_path / "results.csv"))
    write_csv([rerun, cut_short], str(tmp_path / "results_new.csv"))
    rows = read_earlier_results(str(tmp_path))
    by_key = {(r.algo, r.seed, r.timesteps): r.eval_mean for r in rows}
    # Seed 1 comes whole from the newer call: its old 1,000-step row is not mixed with the rerun.
    assert by_key == {("psmpc", 0, 2000): -150.0, ("psmpc", 1, 2000): -160.0, ("sac", 0, 1000): -1200.0}
    assert read_earlier_results(str(tmp_path / "missing")) == []


def test_a_rewrite_of_the_results_interrupted_midway_leaves_the_old_file_whole(tmp_path, monkeypatch) -> None:
    # write_csv rewrote results.csv in place: a sweep killed while writing left a truncated file the resume failed on.
    import csv

    from sb3_psmpc.compare import EvalRow, read_csv, write_csv

    path = str(tmp_path / "results.csv")
    old = [EvalRow("psmpc", "Pendulum-v1", 0, 2000, 10.0, -150.0, 5.0)]
    write_csv(old, path)

    def killed(self, row):  # noqa: ANN001, ANN202
        raise KeyboardInterrupt

    monkeypatch.setattr(csv.DictWriter, "writerow", killed)
    with pytest.raises(KeyboardInterrupt):
        write_csv([*old, EvalRow("sac", "Pendulum-v1", 0, 2000, 3.0, -900.0, 5.0)], path)
    assert read_csv(path) == old


def test_a_sweep_cut_short_twice_keeps_the_first_sweeps_finished_runs(tmp_path, monkeypatch) -> None:
    """The benchmark scripts resume a cut-short sweep; the resumed sweep rewrote results_new.csv with its own runs
    only, so when it was cut short too the first sweep's finished runs were gone from disk (and would be re-run)."""
    import pathlib

    import sb3_psmpc.compare as compare

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parent.parent / "benchmarks"))
    import sample_efficiency

    started: list[int] = []

    def one_run_then_cut(spec: RunSpec) -> list:
        if len(started) == 1:
            raise KeyboardInterrupt("the sweep is cut short")  # Ctrl-C, a job's time limit
        started.append(spec.seed)
        return [compare.EvalRow(spec.algo, spec.env_id, spec.seed, spec.budget, 1.0, -100.0 - spec.seed, 1.0)]

    monkeypatch.setattr(compare, "run_one", one_run_then_cut)
    argv = ["--algos", "psmpc", "--envs", "Pendulum-v1", "--seeds", "0", "1", "2", "--workers", "1", "--out", str(tmp_path)]
    for _ in range(2):
        started.clear()
        with pytest.raises(KeyboardInterrupt):
            sample_efficiency.main(argv)
    assert sorted(r.seed for r in compare.read_earlier_results(str(tmp_path))) == [0, 1]
    started.clear()
    sample_efficiency.main(argv)
    assert started == [2]  # only the run not finished yet
    assert sorted(r.seed for r in compare.read_csv(str(tmp_path / "results.csv"))) == [0, 1, 2]


def test_quickstart_extra_installs_what_the_main_job_uses() -> None:
    """The README's first command installs only the ``plots`` extra and runs ``python -m sb3_psmpc``, which writes
    TensorBoard logs (``--log-dir``) and PNG curves: a fresh machine failed with SB3's "tensorboard is not
    installed" while the tests extra (which has it) hid that here."""
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parents[1]
    plots_line = re.search(r"^plots = \[(.*)\]$", (root / "pyproject.toml").read_text(), re.M)  # no tomllib on 3.10
    assert plots_line is not None
    readme = (root / "README.md").read_text()
    first_block = re.search(r"```bash\n(.*?)```", readme, re.S)
    assert first_block is not None and "python -m sb3_psmpc" in first_block.group(1)
    assert '".[plots]"' in first_block.group(1)
    main_args = (root / "sb3_psmpc" / "__main__.py").read_text()
    assert "--log-dir" in main_args  # so the job logs to TensorBoard
    names = {re.split(r"[<>=\[ ]", dep.strip().strip('"'))[0] for dep in plots_line.group(1).split(",")}
    assert {"tensorboard", "matplotlib"} <= names


def test_the_budget_is_evaluated_after_learns_last_update(monkeypatch) -> None:
    """A PSMPC episode that ends on the budget's last step is refitted inside learn(); the budget's score must see it."""
    from sb3_psmpc import compare

    seen: list[tuple[int, int]] = []
    evaluate = compare.TimedEvalCallback.evaluate

    def recording_evaluate(self, timesteps=None) -> None:
        seen.append((self.model.num_timesteps, self.model._n_updates))
        evaluate(self, timesteps)

    monkeypatch.setattr(compare.TimedEvalCallback, "evaluate", recording_evaluate)
    # learning_starts 200 = one random episode, fitted when it ends; the MPC episode ending at 400 is fitted too.
    spec = RunSpec("psmpc", "Pendulum-v1", 0, 400, 200, 1, {**TINY, "learning_starts": 200, "train_freq": 1})
    rows = compare.run_one(spec)
    assert [r.timesteps for r in rows] == [200, 400]
    assert seen == [(200, 1), (400, 2)]  # each after the fit on the episode that ended there


def test_every_evaluation_starts_from_the_same_states() -> None:
    """SAC before its learning_starts never updates: with the eval env re-seeded, both evaluations must agree."""
    from sb3_psmpc import compare

    spec = RunSpec("sac", "Pendulum-v1", 3, 400, 200, 2, {"learning_starts": 1000})
    rows = compare.run_one(spec)
    assert [r.timesteps for r in rows] == [200, 400]
    assert rows[0].eval_mean == rows[1].eval_mean and rows[0].eval_std == rows[1].eval_std


def test_a_mid_run_evaluation_scores_the_model_refit_on_the_episode_that_just_ended(monkeypatch) -> None:
    import sb3_psmpc.compare as compare

    seen: list[tuple[int, int]] = []  # (env steps, model fits) at each evaluation
    evaluate = compare.seeded_evaluation

    def recording(policy, eval_env, seed, n_eval_episodes):
        seen.append((policy.num_timesteps, policy._n_updates))
        return evaluate(policy, eval_env, seed, n_eval_episodes)

    monkeypatch.setattr(compare, "seeded_evaluation", recording)
    # Pendulum's episodes are 200 steps: the fit at learning_starts (20), then a refit after each episode. The
    # evaluation at 200 must come after the refit on that episode, as the budget's own does.
    rows = run_one(RunSpec("psmpc", "Pendulum-v1", 0, 400, 200, 1, TINY))
    assert seen == [(200, 2), (400, 3)]
    assert [r.timesteps for r in rows] == [200, 400]


def test_the_oracle_planner_simulates_what_the_env_observes_from_the_harness_start_states(monkeypatch) -> None:
    import pathlib

    import gymnasium as gym
    import torch as th

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parent.parent / "benchmarks"))
    import oracle_planner

    env = gym.make("Pusher-v5")
    obs, _ = env.reset(seed=0)
    planner = oracle_planner.SimulatorPlanner(env, "cem", 8, 2, 1, 5)
    planner.obs_now = th.as_tensor(obs, dtype=th.float32).reshape(1, -1)
    assert env.action_space.shape is not None
    actions = th.rand(1, 1, 5, env.action_space.shape[0], generator=th.Generator().manual_seed(0)) * 4 - 2
    predicted_obs, predicted_next = planner.rollout_observations(actions)
    for t in range(5):
        np.testing.assert_allclose(predicted_obs[0, t].numpy(), obs, atol=1e-5)
        obs, *_ = env.step(actions[0, 0, t].numpy())
        # Pusher observes body positions (fingertip, object), which mj_step leaves one substep behind the joints.
        np.testing.assert_allclose(predicted_next[0, t].numpy(), obs, atol=1e-5)

    # Its episodes start where the harness's evaluation starts: the first from reset(seed), the next ones unseeded.
    from sb3_psmpc.compare import EpisodeResult

    seeds: list[int | None] = []

    def episode(model, env, on_step=None, seed=None):
        seeds.append(seed)
        return EpisodeResult(0.0, 1, {}, {})

    monkeypatch.setattr(oracle_planner, "deterministic_episode", episode)
    oracle_planner.main(["--env", "Pusher-v5", "--configs", "cem:8:2:1:3", "--episodes", "3", "--seed", "1000"])
    assert seeds == [1000, None, None]


@pytest.mark.parametrize(
    "budget, eval_freq, eval_points, expected",
    [
        # 300 steps, eval_freq 42 (7 points): 294 and 300 were both evaluated, eight points, two of nearly one model.
        (300, 42, None, [42, 84, 126, 168, 210, 252, 300]),
        # 10 steps in 4 points (the benchmarks' --eval-points): eval_freq 2 gave five, at 2, 4, 6, 8 and 10.
        (10, 2, 4, [2, 4, 6, 10]),
    ],
)
def test_a_budget_off_the_eval_grid_gets_the_evaluations_asked_for(
    monkeypatch, budget: int, eval_freq: int, eval_points: int | None, expected: list[int]
) -> None:
    from sb3_psmpc import compare

    monkeypatch.setattr(compare.TimedEvalCallback, "_evaluate_one", lambda self, *args: None)
    seen: list[int] = []
    evaluate = compare.TimedEvalCallback.evaluate

    def recording_evaluate(self, timesteps=None) -> None:
        seen.append(self.model.num_timesteps if timesteps is None else timesteps)
        evaluate(self, timesteps)

    monkeypatch.setattr(compare.TimedEvalCallback, "evaluate", recording_evaluate)
    compare.run_one(RunSpec("sac", "Pendulum-v1", 0, budget, eval_freq, 1, {}, eval_points=eval_points))
    assert seen == expected


def _sample_efficiency(monkeypatch):  # type: ignore[no-untyped-def]
    import pathlib

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parent.parent / "benchmarks"))
    import sample_efficiency

    return sample_efficiency


def test_a_sweep_with_other_settings_does_not_take_the_folders_runs_for_its_own(tmp_path, monkeypatch, capsys) -> None:
    # A finished CEM run in --out stood for the iCEM one: the resume keyed runs on (algo, env, seed) alone.
    import sb3_psmpc.compare as compare

    sample_efficiency = _sample_efficiency(monkeypatch)
    ran: list[dict] = []

    def fake_run(spec: RunSpec) -> list:
        ran.append(spec.overrides)
        assert spec.eval_points == 4  # the sweep's own count, which bounds the mid-run evaluations
        return [compare.EvalRow(spec.algo, spec.env_id, spec.seed, spec.budget, 1.0, -150.0, 1.0)]

    monkeypatch.setattr(compare, "run_one", fake_run)
    argv = ["--algos", "psmpc", "--envs", "Pendulum-v1", "--seeds", "0", "--workers", "1", "--eval-points", "4"]
    argv += ["--out", str(tmp_path)]
    sample_efficiency.main(argv)
    with pytest.raises(SystemExit):
        sample_efficiency.main([*argv, "--overrides", '{"optimizer": "icem"}'])
    assert "holds runs made with other settings (overrides: {} there, {'optimizer': 'icem'} here)" in capsys.readouterr().err
    sample_efficiency.main(argv)  # the same settings resume (nothing left to run)
    assert ran == [{}]
    with pytest.raises(SystemExit):  # another budget: the folder's 2,000-step run is not this sweep's
        sample_efficiency.main([*argv, "--budget", "500"])
    assert "budget: {'Pendulum-v1': 2000} there, {'Pendulum-v1': 500} here" in capsys.readouterr().err
    sample_efficiency.main([*argv, "--budget", "2000"])  # Pendulum's own budget: the same setting (it was refused)
    assert ran == [{}]
    # Budgets are compared per env: a 2,000-step sweep of two envs and one of Pendulum alone share Pendulum's runs.
    mixed = tmp_path / "mixed"
    both = [*argv[:3], "Pendulum-v1", "InvertedPendulum-v5", *argv[4:-1], str(mixed), "--budget", "2000"]
    sample_efficiency.main(both)
    sample_efficiency.main([*argv[:-1], str(mixed), "--budget", "2000"])
    sample_efficiency.main([*argv[:-1], str(mixed)])
    assert len(ran) == 3  # the two runs of the first sweep, then nothing left to run
    with pytest.raises(SystemExit):  # InvertedPendulum's own budget is 3,000: its 2,000-step run is not this one
        sample_efficiency.main([*argv[:3], "InvertedPendulum-v5", *argv[4:-1], str(mixed)])
    assert "budget: {'InvertedPendulum-v5': 2000} there, {'InvertedPendulum-v5': 3000} here" in capsys.readouterr().err
    # A sweep whose runs all failed leaves settings.json but no run: the corrected command may use the folder.
    failed = tmp_path / "failed"
    failed.mkdir()
    (failed / "settings.json").write_text('{"overrides": {"horizn": 5}}')
    sample_efficiency.main([*argv[:-1], str(failed), "--overrides", '{"horizon": 5}'])
    assert ran[-1] == {"horizon": 5}


@pytest.mark.parametrize(
    "args, message",
    [
        (["--eval-points", "0"], "--eval-points must be >= 1"),
        (["--budget", "0"], "--budget must be >= 1"),
        (["--envs", "HalfCheetah-v5"], "no budget is known for ['HalfCheetah-v5']"),
        (["--overrides", "[1]"], "--overrides must be a JSON object"),
        (["--algos", "sca"], "invalid choice: 'sca'"),  # it failed only after every other run of the sweep
    ],
)
def test_the_sample_efficiency_script_refuses_bad_arguments_by_name(args, message, tmp_path, monkeypatch, capsys) -> None:
    sample_efficiency = _sample_efficiency(monkeypatch)
    with pytest.raises(SystemExit):
        sample_efficiency.main(["--algos", "psmpc", "--seeds", "0", "--out", str(tmp_path), *args])
    assert message in capsys.readouterr().err


def test_summarize_only_on_a_folder_without_results_says_so(tmp_path, monkeypatch, capsys) -> None:
    # It read results.csv alone: a folder holding only progress.csv got an empty summary and then a matplotlib error.
    sample_efficiency = _sample_efficiency(monkeypatch)
    (tmp_path / "progress.csv").write_text("algo,env_id,seed,timesteps,train_seconds,eval_mean,eval_std\n")
    with pytest.raises(SystemExit):
        sample_efficiency.main(["--summarize-only", "--out", str(tmp_path)])
    assert "holds no results.csv or results_new.csv rows to summarise" in capsys.readouterr().err


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failed_run_does_not_lose_the_rows_of_the_others(tmp_path, capsys, workers: int) -> None:
    # With a pool, the first failure left the `with` block, which still ran every other job to its end, and their
    # rows were dropped: results.csv missed them and a resumed sweep ran them again.
    specs = [
        RunSpec("psmpc", "Pendulum-v1", 0, 40, 40, 1, {"horizn": 3}),  # a typo: fails at construction
        RunSpec("sac", "Pendulum-v1", 1, 40, 40, 1, {"learning_starts": 10}),
    ]
    csv_path = tmp_path / "results_new.csv"
    with pytest.raises(RuntimeError, match=r"1 of 2 runs failed .*psmpc Pendulum-v1 seed 0: TypeError.*horizn"):
        run_many(specs, workers=workers, csv_path=str(csv_path))
    assert [(row.algo, row.seed, row.timesteps) for row in read_csv(str(csv_path))] == [("sac", 1, 40)]
    err = capsys.readouterr().err  # said as it happened, with its traceback, not only at the sweep's end
    assert "run failed: psmpc Pendulum-v1 seed 0" in err and "Traceback" in err


def test_distill_refuses_bad_arguments_and_a_folder_of_runs_made_with_other_settings(tmp_path, monkeypatch, capsys) -> None:
    # distill.py checked nothing: --eval-points 0 was a ZeroDivisionError, an env without a budget a KeyError,
    # --budget 0 silently the env's budget; and a second call into the same --out kept the first call's runs
    # (made with other overrides) in its summary, scored against a random baseline of another episode count.
    import pathlib
    import sys

    import sb3_psmpc.compare as compare

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parent.parent / "benchmarks"))
    import distill

    def fake_run(spec: RunSpec) -> list:
        return [
            compare.EvalRow(algo, spec.env_id, spec.seed, spec.budget, 1.0, mean, 0.0)
            for algo, mean in (("psmpc-actor/planner", -150.0), ("psmpc-actor", -160.0))
        ]

    monkeypatch.setattr(compare, "run_one", fake_run)
    monkeypatch.setattr(distill, "latency", lambda path, env_id: (1e-4, 0.1))
    monkeypatch.setattr(distill, "random_return", lambda env_id, episodes=10, seed=0: -1000.0)
    common = ["--envs", "Pendulum-v1", "--workers", "1", "--budget", "400", "--out", str(tmp_path)]
    for argv, message in (
        ([*common, "--eval-points", "0"], "--eval-points must be >= 1, got 0"),
        ([*common, "--budget", "0"], "--budget must be >= 1, got 0"),
        (["--envs", "HalfCheetah-v5", "--out", str(tmp_path)], "no budget is known for ['HalfCheetah-v5']"),
    ):
        with pytest.raises(SystemExit):
            distill.main(argv)
        assert message in capsys.readouterr().err
    distill.main([*common, "--seeds", "0", "--overrides", '{"cem_iterations": 6}'])
    with pytest.raises(SystemExit):
        distill.main([*common, "--seeds", "1"])
    assert "holds runs made with other settings (overrides: {'cem_iterations': 6} there, {} here)" in capsys.readouterr().err
    distill.main([*common, "--seeds", "1", "--overrides", '{"cem_iterations": 6}'])  # the same settings add seeds
    assert sorted({row.seed for row in read_csv(str(tmp_path / "results.csv"))}) == [0, 1]
    sys.modules.pop("distill", None)


def test_the_sample_efficiency_target_is_judged_at_its_budget_in_a_longer_sweep(tmp_path, monkeypatch, capsys) -> None:
    # With --budget 4000 the 2,000-step target of Pendulum-v1 was judged on each seed's 4,000-step row.
    import sb3_psmpc.compare as compare

    sample_efficiency = _sample_efficiency(monkeypatch)

    def fake_run(spec: RunSpec) -> list:
        return [
            compare.EvalRow(spec.algo, spec.env_id, spec.seed, 2000, 1.0, -180.0, 1.0),
            compare.EvalRow(spec.algo, spec.env_id, spec.seed, 4000, 2.0, -230.0, 1.0),
        ]

    monkeypatch.setattr(compare, "run_one", fake_run)
    argv = ["--algos", "psmpc", "--envs", "Pendulum-v1", "--seeds", "0", "--workers", "1", "--budget", "4000"]
    sample_efficiency.main([*argv, "--out", str(tmp_path)])
    assert "| Pendulum-v1 | >= -200.0 | 1/1 |" in capsys.readouterr().out


def test_the_arm_and_planner_sweep_evaluations_play_the_harness_start_states(monkeypatch) -> None:
    # arm_reach seeded its eval env once, so each evaluation point played other goals; planner_sweep reset(seed=)
    # before an episode that reset again, so its episodes were start states 2 to N + 1 of the seeding.
    import pathlib
    from types import SimpleNamespace

    from sb3_psmpc.compare import EpisodeResult

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).parent.parent / "benchmarks"))
    import arm_reach
    import planner_sweep

    seeds: list[int | None] = []
    resets: list[int | None] = []

    def episode(model, env, on_step=None, seed=None):  # noqa: ANN001, ANN202
        seeds.append(seed)
        return EpisodeResult(-1.0, 1, {"distance": 0.5}, {"reward_dist": -1.0})

    class Env:
        def reset(self, seed=None):  # noqa: ANN001, ANN202
            resets.append(seed)

    for module in (arm_reach, planner_sweep):
        monkeypatch.setattr(module, "deterministic_episode", episode)
    for _ in range(2):
        arm_reach.evaluate_final_distance(None, Env(), 3, 1000)
    assert seeds == [1000, None, None] * 2 and resets == []
    seeds.clear()
    model = SimpleNamespace(policy=SimpleNamespace(planner=SimpleNamespace(evaluator=SimpleNamespace(model_evaluations=0))))
    planner_sweep.evaluate(model, Env(), 3, 1000)  # type: ignore[arg-type]
    assert seeds == [1000, None, None] and resets == []


def test_overrides_tag_names_equal_overrides_alike_and_others_apart() -> None:
    from sb3_psmpc.compare import overrides_tag

    assert overrides_tag({"a": 1, "b": [2]}) == overrides_tag({"b": [2], "a": 1}) != overrides_tag({"a": 2, "b": [2]})


def test_the_summary_says_when_no_evaluation_was_at_the_targets_budget(tmp_path, monkeypatch) -> None:
    # A sweep with another --budget left the env's target line out: the summary read as if PSMPC had not been run.
    import sb3_psmpc.compare as compare

    sample_efficiency = _sample_efficiency(monkeypatch)

    def fake_run(spec: RunSpec) -> list:
        return [compare.EvalRow(spec.algo, spec.env_id, spec.seed, spec.budget, 1.0, -150.0, 1.0)]

    monkeypatch.setattr(compare, "run_one", fake_run)
    argv = ["--algos", "psmpc", "--envs", "Pendulum-v1", "--seeds", "0", "--workers", "1", "--out", str(tmp_path)]
    sample_efficiency.main([*argv, "--budget", "500"])
    summary = (tmp_path / "summary.md").read_text()
    assert "| Pendulum-v1 | >= -200.0 | not evaluated at its budget of 2000 steps (evaluated at [500]) |" in summary
    sample_efficiency.main([*argv[:-1], str(tmp_path / "at_budget")])
    assert "| Pendulum-v1 | >= -200.0 | 1/1 |" in (tmp_path / "at_budget" / "summary.md").read_text()
