"""One harness for PSMPC, MPC and SAC: same envs, seeds, ``EvalCallback`` protocol, CSV and markdown out.

``python -m sb3_psmpc.compare --algos psmpc mpc sac --envs Pendulum-v1 --seeds 0 1 2 --out results/pendulum``

Every run is an independent job (algo, env, seed, budget) executed in a local process pool. Each evaluation is
``n_eval_episodes`` deterministic episodes on a separately seeded env, re-seeded before every evaluation, so that
all evaluations of a seed (each eval point, the planner and the actor, every algorithm) face the same start states;
the budget itself is scored on the model ``learn`` returns. The wall-clock recorded beside each evaluation
excludes the time spent evaluating, so curves against seconds show training cost only.

A sweep into an ``--out`` that holds an earlier one's runs resumes it: their rows are kept and their finished runs
not repeated, if both were made with the same settings (``settings.json``; other settings are refused).
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_psmpc.rewards import is_goal_space

__all__ = [
    "RunSpec",
    "EvalRow",
    "EpisodeResult",
    "deterministic_episode",
    "seeded_evaluation",
    "TimedEvalCallback",
    "run_one",
    "run_many",
    "summarize",
    "write_csv",
    "read_csv",
    "read_earlier_results",
    "check_sweep_arguments",
    "check_sweep_settings",
    "overrides_tag",
    "plot",
    "main",
]

#: ``psmpc-actor`` is PSMPC with ``distill=True``: its rows hold the actor's evaluations under ``psmpc-actor`` and
#: the same run's planner under ``psmpc-actor/planner`` (the paper's Fig. 5 compares the two).
ALGOS = ("psmpc", "mpc", "sac", "psmpc-actor")
# The eval env of seed s is seeded s + EVAL_SEED_OFFSET (and re-seeded so at every evaluation).
EVAL_SEED_OFFSET = 1000


@dataclass
class RunSpec:
    """One training run of the comparison.

    :param algo: ``"psmpc"``, ``"mpc"``, ``"sac"`` or ``"psmpc-actor"`` (PSMPC with distillation, its actor evaluated too)
    :param env_id: gymnasium id
    :param seed: seed of the algorithm and the training env (the eval env gets ``seed + 1000``)
    :param budget: env steps of training
    :param eval_freq: env steps between evaluations (the budget itself is always evaluated)
    :param n_eval_episodes: deterministic episodes per evaluation
    :param overrides: constructor kwargs replacing the YAML's (PSMPC/MPC) or SB3's defaults (SAC)
    :param log_dir: TensorBoard logs (in ``<algo>_<env>_<seed>_1``) and the final saved model
        (``<algo>_<env>_<seed>.zip``) go here
    :param progress_csv: each evaluation is appended to this CSV as soon as it is made, so a run that is cut
        short (hours-long HalfCheetah runs) keeps what it measured
    :param eval_points: evaluations in all, the budget's included: at most ``eval_points - 1`` mid-run ones (the
        first multiples of ``eval_freq``), for a budget that ``eval_freq = budget // eval_points`` does not divide;
        ``None``: every multiple of ``eval_freq``
    """

    algo: str
    env_id: str
    seed: int
    budget: int
    eval_freq: int
    n_eval_episodes: int = 10
    overrides: dict[str, Any] = field(default_factory=dict)
    log_dir: str | None = None
    progress_csv: str | None = None
    eval_points: int | None = None


@dataclass
class EvalRow:
    algo: str
    env_id: str
    seed: int
    timesteps: int
    train_seconds: float
    eval_mean: float
    eval_std: float


@dataclass
class EpisodeResult:
    """One evaluation episode: its return and length, the last step's ``info``, and the episode sums of the
    ``info`` entries named ``reward_*`` (the parts of the reward that MuJoCo envs report, e.g. Reacher's distance)."""

    episode_return: float
    steps: int
    last_info: dict[str, Any]
    reward_parts: dict[str, float]


def deterministic_episode(
    model: Any,
    env: Any,
    on_step: Callable[[np.ndarray, np.ndarray, np.ndarray, bool], None] | None = None,
    seed: int | None = None,
) -> EpisodeResult:
    """Run one deterministic episode of ``model`` on a (non-vectorised) gymnasium ``env``, from its next reset.

    ``episode_start`` is passed as SB3's ``evaluate_policy`` passes it, so the planner starts each episode with a
    fresh plan.

    :param on_step: called after every step with ``(obs, action, next_obs, terminated)``, e.g. to check a model's
        predictions along the way
    :param seed: of this episode's reset. The harness's evaluation seeds its first episode's reset and leaves the
        next ones unseeded: pass ``seed`` to the first call of a sequence, ``None`` to the others, to play the same
        start states
    """
    obs, _ = env.reset(seed=seed)
    state, start, done = None, True, False
    total, steps, info = 0.0, 0, {}
    parts: dict[str, float] = {}
    while not done:
        action, state = model.predict(obs, state=state, episode_start=np.array([start]), deterministic=True)
        next_obs, reward, terminated, truncated, info = env.step(action)
        if on_step is not None:
            on_step(obs, action, next_obs, terminated)
        obs = next_obs
        start, done, steps, total = False, terminated or truncated, steps + 1, total + float(reward)
        for key, value in info.items():
            if key.startswith("reward_"):
                parts[key] = parts.get(key, 0.0) + float(value)
    return EpisodeResult(total, steps, dict(info), parts)


def seeded_evaluation(policy: Any, eval_env: Any, seed: int, n_eval_episodes: int) -> list[float]:
    """Returns of ``n_eval_episodes`` deterministic episodes from the start states of the eval seeding of ``seed``.

    The env is re-seeded first, so every evaluation of a seed (each eval point, the planner and the actor, every
    algorithm) faces the same start states: returns vary more between Pendulum's start states than between the
    policies compared.
    """
    eval_env.seed(seed + EVAL_SEED_OFFSET)
    returns, _ = evaluate_policy(
        policy, eval_env, n_eval_episodes=n_eval_episodes, deterministic=True, return_episode_rewards=True
    )
    assert isinstance(returns, list)  # return_episode_rewards=True
    return [float(r) for r in returns]


def _make_model(spec: RunSpec, env: Any) -> Any:
    if spec.algo in ("psmpc", "mpc", "psmpc-actor"):
        from sb3_psmpc import MPC, PSMPC, load_hyperparams

        try:
            kwargs = load_hyperparams(spec.env_id)
        except KeyError:
            kwargs = {}
        kwargs.update(spec.overrides)
        cls = MPC if spec.algo == "mpc" else PSMPC
        if spec.algo == "mpc":
            kwargs.pop("exploration", None)
        if spec.algo == "psmpc-actor":
            kwargs["distill"] = True
        return cls("MlpPolicy", env, seed=spec.seed, tensorboard_log=spec.log_dir, **kwargs)
    if spec.algo == "sac":
        from stable_baselines3 import SAC

        policy = "MultiInputPolicy" if isinstance(env.observation_space, spaces.Dict) else "MlpPolicy"  # a GoalEnv's
        return SAC(policy, env, seed=spec.seed, tensorboard_log=spec.log_dir, **spec.overrides)
    raise ValueError(f"Unknown algo {spec.algo!r}; choose from {ALGOS}")


class TimedEvalCallback(BaseCallback):
    """Evaluate every ``eval_freq`` steps; record each result with the training wall-clock (evaluations excluded).

    It does what SB3's ``EvalCallback`` does (deterministic ``evaluate_policy`` on a separate env) and keeps
    every episode's return, so that the CSV holds the spread of each evaluation.
    """

    def __init__(self, spec: RunSpec, eval_env: Any, rows: list[EvalRow]) -> None:
        super().__init__()
        self.spec = spec
        self.eval_env = eval_env
        self.rows = rows
        self.eval_seconds = 0.0
        self.start = 0.0
        self._deferred: int | None = None  # env steps of an evaluation due, waiting for the refit before it
        self._mid_run_evaluations = 0

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()

    def _evaluate_one(self, policy: Any, algo: str, train_seconds: float, log_key: str, timesteps: int) -> None:
        returns = seeded_evaluation(policy, self.eval_env, self.spec.seed, self.spec.n_eval_episodes)
        self.rows.append(
            EvalRow(
                algo,
                self.spec.env_id,
                self.spec.seed,
                timesteps,
                round(train_seconds, 3),
                float(np.mean(returns)),
                float(np.std(returns)),
            )
        )
        self.logger.record(log_key, float(np.mean(returns)))
        # Written at this evaluation's step, as SB3's EvalCallback does: recorded only, it appeared at the model's next
        # dump under that later step, and the evaluation at the budget (after learn returned) never appeared.
        self.logger.dump(timesteps)
        if self.spec.progress_csv:
            write_csv(self.rows[-1:], self.spec.progress_csv, append=True)

    def evaluate(self, timesteps: int | None = None) -> None:
        """Evaluate now, recorded at ``timesteps`` env steps (default: the model's count)."""
        self._deferred = None
        timesteps = self.model.num_timesteps if timesteps is None else timesteps
        began = time.perf_counter()
        train_seconds = began - self.start - self.eval_seconds
        actor = getattr(self.model, "actor", None)
        if self.spec.algo == "psmpc-actor" and actor is not None:
            self._evaluate_one(self.model.policy, "psmpc-actor/planner", train_seconds, "eval/mean_reward", timesteps)
            self._evaluate_one(actor, "psmpc-actor", train_seconds, "eval/actor_mean_reward", timesteps)
        else:
            self._evaluate_one(self.model, self.spec.algo, train_seconds, "eval/mean_reward", timesteps)
        self.eval_seconds += time.perf_counter() - began

    def _on_step(self) -> bool:
        if self._deferred is not None:
            self.evaluate(self._deferred)  # no refit came since: the model is still the one of that step
        # The budget's own evaluation waits until learn() returns (run_one), after learn's last fit; a multiple of
        # eval_freq closer to the budget than half of it is left to that one (300 steps, eval_freq 42: 294 and 300
        # were two evaluations of nearly one model, one more than the points asked for).
        due = self.spec.eval_freq > 0 and self.n_calls % self.spec.eval_freq == 0
        if self.spec.eval_points is not None and self._mid_run_evaluations >= self.spec.eval_points - 1:
            due = False  # 10 steps in 4 points: eval_freq 2 would give 2, 4, 6, 8 and 10
        if due and self.spec.budget - self.num_timesteps >= self.spec.eval_freq / 2:
            self._mid_run_evaluations += 1
            if hasattr(self.model, "_refit_due"):
                # PSMPC/MPC: an episode that ends here has not been fitted on yet; its refit comes before the next
                # action, and the evaluation after it.
                self._deferred = self.num_timesteps
            else:
                self.evaluate()
        return True

    def _on_rollout_start(self) -> None:
        # PSMPC calls this right after each refit (and at the start of learn).
        if self._deferred is not None:
            self.evaluate(self._deferred)


def _register_robotics(env_id: str) -> None:
    """Register gymnasium-robotics' envs (the ``robotics`` extra) when ``env_id`` is not known yet and they are there."""
    if env_id in gym.registry:
        return
    try:
        import gymnasium_robotics
    except ImportError:
        return  # gym.make names the unknown id
    gym.register_envs(gymnasium_robotics)


def run_one(spec: RunSpec) -> list[EvalRow]:
    """Train one algorithm on one env and seed; evaluate every ``eval_freq`` steps and at the end."""
    import torch as th
    from stable_baselines3.common.env_util import make_vec_env

    import sb3_psmpc.envs  # noqa: F401  (our own env ids)

    if os.environ.get("SB3_PSMPC_THREADS"):
        th.set_num_threads(int(os.environ["SB3_PSMPC_THREADS"]))
    _register_robotics(spec.env_id)
    env: Any = make_vec_env(spec.env_id, n_envs=1, seed=spec.seed)
    flatten_goal = spec.algo != "sac" and is_goal_space(env.observation_space)
    if flatten_goal:
        # PSMPC flattens a GoalEnv itself and scores plans with its compute_reward, so it takes the env, not a VecEnv
        # (the model's seed seeds it); the planner and the actor are evaluated on the same flat observations.
        env.close()
        env = Monitor(gym.make(spec.env_id))
    eval_wrapper = FlattenObservation if flatten_goal else None
    eval_env = make_vec_env(spec.env_id, n_envs=1, seed=spec.seed + EVAL_SEED_OFFSET, wrapper_class=eval_wrapper)
    rows: list[EvalRow] = []
    callback = TimedEvalCallback(spec, eval_env, rows)
    model = _make_model(spec, env)
    run_name = f"{spec.algo}_{spec.env_id.replace('/', '_')}_{spec.seed}"
    # Named after the run: with SB3's default (the class name) a sweep's folders were PSMPC_1, PSMPC_2, ... in the
    # order the runs happened to start, so which was which could not be told.
    model.learn(spec.budget, callback=callback, tb_log_name=run_name)
    if not rows or rows[-1].timesteps != model.num_timesteps:
        callback.evaluate()  # the model learn() returned, after its last update
    if spec.log_dir:
        model.save(os.path.join(spec.log_dir, run_name))
    return rows


def run_many(
    specs: Sequence[RunSpec],
    workers: int = 2,
    csv_path: str | None = None,
    ray_address: str | None = None,
    initial_rows: Sequence[EvalRow] = (),
) -> list[EvalRow]:
    """Run jobs in a local process pool (``workers=1``: in this process), or as Ray tasks, in the order given.

    With ``csv_path``, the CSV is rewritten as each job finishes, so a long sweep keeps what it has done.

    :param ray_address: a Ray cluster to send the jobs to (``"auto"``, ``"ray://host:10001"``, or ``"local"`` to
        start one on this machine); needs the ``ray`` extra
    :param initial_rows: rows of runs an earlier call finished, returned ahead of the new ones and written with
        every rewrite of ``csv_path``: a resumed sweep that is cut short again must not lose them
    """
    rows: list[EvalRow] = list(initial_rows)
    failed: list[tuple[RunSpec, BaseException]] = []

    def done(spec: RunSpec, get_rows: Callable[[], list[EvalRow]]) -> None:
        # A failed job must not cost the others theirs: the pool runs every job anyway, and the rows of those
        # finishing after a failure were dropped (a resumed sweep re-ran them). Failures are raised at the end.
        try:
            job_rows = get_rows()
        except Exception as error:
            failed.append((spec, error))
            # Said now, with its traceback: the sweep goes on for hours, and the final error chains the first only.
            print(f"run failed: {spec.algo} {spec.env_id} seed {spec.seed}:", file=sys.stderr)
            traceback.print_exception(error, file=sys.stderr)
            return
        rows.extend(job_rows)
        if csv_path:
            write_csv(rows, csv_path)

    def finish() -> list[EvalRow]:
        if failed:
            names = "; ".join(
                f"{spec.algo} {spec.env_id} seed {spec.seed}: {type(error).__name__}: {error}" for spec, error in failed
            )
            finished = len(rows) - len(initial_rows)
            where = f" ({csv_path} holds the {finished} rows of those that finished)" if csv_path and finished else ""
            raise RuntimeError(f"{len(failed)} of {len(specs)} runs failed{where}: {names}") from failed[0][1]
        return rows

    if ray_address is not None:
        try:
            import ray
        except ImportError as error:
            raise ImportError("--ray-address needs Ray: pip install 'sb3-psmpc[ray]'") from error
        if not ray.is_initialized():
            ray.init(
                address=None if ray_address == "local" else ray_address, num_cpus=workers if ray_address == "local" else None
            )
        remote_run = ray.remote(num_cpus=1)(run_one)
        spec_of = {remote_run.remote(spec): spec for spec in specs}
        pending = list(spec_of)
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            done(spec_of[finished[0]], functools.partial(ray.get, finished[0]))
        return finish()

    if workers <= 1:
        for spec in specs:
            done(spec, functools.partial(run_one, spec))
        return finish()
    os.environ.setdefault("SB3_PSMPC_THREADS", "1")  # one core per worker
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_one, spec): spec for spec in specs}
        for future in as_completed(futures):
            done(futures[future], future.result)
    return finish()


def check_sweep_arguments(
    parser: argparse.ArgumentParser, args: argparse.Namespace, budgets: Sequence[str], needs_budgets: bool = True
) -> None:
    """Refuse (``parser.error``) a benchmark sweep's counts below 1, ``--overrides`` that are not keyword arguments,
    and (``needs_budgets``) an env of ``args.envs`` outside ``budgets`` without ``--budget``."""
    for name in ("budget", "eval_points", "n_eval_episodes", "workers"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    unknown = [env_id for env_id in args.envs if env_id not in budgets]
    if unknown and args.budget is None and needs_budgets:
        parser.error(f"no budget is known for {unknown} (only for {list(budgets)}): pass --budget")
    if not isinstance(args.overrides, dict):
        parser.error(f"--overrides must be a JSON object of keyword arguments, got {args.overrides!r}")


def overrides_tag(overrides: Mapping[str, Any]) -> str:
    """A short name for a dict of keyword arguments (the same for equal dicts, whatever their order), for the file
    name of a model cached by a benchmark, so one trained with other arguments is not taken for it."""
    import hashlib

    return hashlib.sha1(json.dumps(overrides, sort_keys=True, default=repr).encode()).hexdigest()[:10]


def check_sweep_settings(
    parser: argparse.ArgumentParser,
    args: argparse.Namespace,
    previous: Sequence[EvalRow],
    default_budgets: Mapping[str, int] | None = None,
) -> None:
    """Write a benchmark sweep's settings (those its runs' numbers depend on) into ``args.out`` (``settings.json``),
    or refuse (``parser.error``) to add runs made with other settings to the runs it holds: a resumed sweep keeps
    them, and one summary would mix the two.

    :param default_budgets: each env's budget without ``--budget``. Given, the budget is kept per env and compared
        for the envs both sweeps name: ``--budget 2000`` is then the same setting as none on Pendulum-v1 (whose own
        budget it is), whichever other envs either sweep ran.
    """
    out = args.out

    def budgets_of(value: Any) -> Any:
        """``value`` (a settings.json budget, or ``args.budget``) per env of this sweep, where the defaults are known."""
        if default_budgets is None or isinstance(value, dict):
            return value
        return {env_id: value if value is not None else default_budgets.get(env_id) for env_id in args.envs}

    settings = {
        "overrides": args.overrides,
        "n_eval_episodes": args.n_eval_episodes,
        "eval_points": getattr(args, "eval_points", None),  # a benchmark's; the harness sets eval_freq instead
        **({"eval_freq": args.eval_freq} if getattr(args, "eval_freq", None) is not None else {}),
        "budget": budgets_of(args.budget),
    }
    path = os.path.join(out, "settings.json")
    if os.path.exists(path) and previous:  # a sweep that finished no run holds none to mix
        with open(path) as file:
            earlier = json.load(file)
        earlier["budget"] = budgets_of(earlier.get("budget"))
        differ = {key: (earlier.get(key), value) for key, value in settings.items() if earlier.get(key) != value}
        if isinstance(earlier["budget"], dict) and isinstance(settings["budget"], dict):
            then, now = earlier["budget"], settings["budget"]
            other = [env_id for env_id in now if env_id in then and then[env_id] != now[env_id]]
            differ.pop("budget", None)
            if other:
                differ["budget"] = ({env_id: then[env_id] for env_id in other}, {env_id: now[env_id] for env_id in other})
            # The earlier sweep's other envs stay in settings.json.
            settings["budget"] = {**then, **now}
        if differ:
            changes = ", ".join(f"{key}: {old!r} there, {new!r} here" for key, (old, new) in differ.items())
            parser.error(f"{out} holds runs made with other settings ({changes}): pass another --out")
    elif previous:
        print(f"{out} holds runs from before settings.json was written: resuming them with these settings")
    os.makedirs(out, exist_ok=True)
    with open(path, "w") as file:
        json.dump(settings, file, indent=1)


def write_csv(rows: Sequence[EvalRow], path: str, append: bool = False) -> None:
    """Write ``rows`` to ``path`` (``append``: add them to it; the header is written when the file is new)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    new_file = not append or not os.path.exists(path)
    # A rewrite goes to a temporary file that then replaces path: a sweep killed while rewriting results.csv (the
    # time limit a resume is for) left a truncated file that the resume could not read.
    target = path if append else f"{path}.tmp"
    with open(target, "a" if append else "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(EvalRow.__dataclass_fields__))
        if new_file:
            writer.writeheader()
        for row in rows:
            writer.writerow(asdict(row))
    if not append:
        os.replace(target, path)


def read_csv(path: str) -> list[EvalRow]:
    with open(path) as f:
        return [
            EvalRow(
                r["algo"],
                r["env_id"],
                int(r["seed"]),
                int(r["timesteps"]),
                float(r["train_seconds"]),
                float(r["eval_mean"]),
                float(r["eval_std"]),
            )
            for r in csv.DictReader(f)
        ]


def read_earlier_results(out_dir: str) -> list[EvalRow]:
    """The evaluations an earlier call wrote into ``out_dir``, each run (algo, env, seed) whole from one file.

    ``results.csv`` is written when a call ends, ``results_new.csv`` as its runs finish, so a call that was cut
    short left its finished runs only in the latter; a run found in both is taken from ``results_new.csv`` alone,
    so that two runs of the same seed (say, with different evaluation points) are never mixed.
    """

    def read(name: str) -> list[EvalRow]:
        path = os.path.join(out_dir, name)
        return read_csv(path) if os.path.exists(path) else []

    newer = read("results_new.csv")
    rerun = {(r.algo, r.env_id, r.seed) for r in newer}
    return [r for r in read("results.csv") if (r.algo, r.env_id, r.seed) not in rerun] + newer


def summarize(rows: Sequence[EvalRow]) -> str:
    """Markdown table of the final evaluation of each (env, algo): mean and std over seeds, each seed, s/step."""
    final: dict[tuple[str, str], dict[int, EvalRow]] = {}
    for row in rows:
        per_seed = final.setdefault((row.env_id, row.algo), {})
        if row.seed not in per_seed or row.timesteps >= per_seed[row.seed].timesteps:
            per_seed[row.seed] = row
    lines = [
        "| env | algo | steps | eval return (mean ± std over seeds) | per seed | train s / env step |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for (env_id, algo), per_seed in sorted(final.items()):
        returns = np.array([r.eval_mean for r in per_seed.values()])
        steps = max(r.timesteps for r in per_seed.values())
        sec_per_step = np.mean([r.train_seconds / max(r.timesteps, 1) for r in per_seed.values()])
        seeds = ", ".join(f"{s}: {r.eval_mean:.1f}" for s, r in sorted(per_seed.items()))
        lines.append(
            f"| {env_id} | {algo} | {steps} | {returns.mean():.1f} ± {returns.std():.1f} | {seeds} | {sec_per_step:.4f} |"
        )
    return "\n".join(lines)


def plot(rows: Sequence[EvalRow], path: str) -> None:
    """Return vs env steps and vs training seconds, mean ± std over seeds (the paper's Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r.env_id for r in rows})
    fig, axes = plt.subplots(len(envs), 2, figsize=(11, 3.6 * len(envs)), squeeze=False)
    for i, env_id in enumerate(envs):
        for algo in sorted({r.algo for r in rows if r.env_id == env_id}):
            runs = [r for r in rows if r.env_id == env_id and r.algo == algo]
            steps = sorted({r.timesteps for r in runs})
            mean, std, secs = [], [], []
            for s in steps:
                at = [r for r in runs if r.timesteps == s]
                mean.append(np.mean([r.eval_mean for r in at]))
                std.append(np.std([r.eval_mean for r in at]))
                secs.append(np.mean([r.train_seconds for r in at]))
            m, sd = np.array(mean), np.array(std)
            for ax, x in ((axes[i, 0], steps), (axes[i, 1], secs)):
                ax.plot(x, m, marker="o", label=algo)
                ax.fill_between(x, m - sd, m + sd, alpha=0.2)
        axes[i, 0].set(title=f"{env_id}: return vs env steps", xlabel="env steps", ylabel="eval return")
        axes[i, 1].set(title=f"{env_id}: return vs training seconds", xlabel="seconds", xscale="log")
        axes[i, 0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_psmpc.compare", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--algos", nargs="+", default=["psmpc", "mpc", "sac"], choices=ALGOS)
    parser.add_argument("--envs", nargs="+", default=["Pendulum-v1"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--budget", type=int, default=None, help="env steps (default: the YAML's n_timesteps; 10,000 for an env without one)"
    )
    parser.add_argument("--eval-freq", type=int, default=None, help="env steps between evaluations (default: budget/2)")
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--overrides",
        type=json.loads,
        default={},
        help="JSON kwargs for PSMPC/MPC, e.g. '{\"horizon\": 10}'; each replaces the YAML's key whole, as RL Zoo's "
        "--hyperparams do (a policy_kwargs given drops the YAML's policy_kwargs, frozen_obs_dims included)",
    )
    parser.add_argument("--out", default="results/compare")
    parser.add_argument("--log-dir", default=None, help="TensorBoard logs and saved models go here")
    parser.add_argument("--ray-address", default=None, help='run the jobs on a Ray cluster ("local" starts one here)')
    args = parser.parse_args(argv)
    for name in ("budget", "eval_freq"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1 env step, got {getattr(args, name)}")
    for name in ("n_eval_episodes", "workers"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not isinstance(args.overrides, dict):
        parser.error(f"--overrides must be a JSON object of keyword arguments, got {args.overrides!r}")

    from sb3_psmpc import load_hyperparams

    @functools.cache  # read per env once: each call parses the YAML, and the resume asks per earlier row
    def default_budget(env_id: str) -> int:
        try:
            return int(load_hyperparams(env_id, with_meta=True)["n_timesteps"])
        except KeyError:
            return 10_000

    # An earlier sweep's runs in --out are kept and its finished runs not repeated (a second sweep into the folder
    # rewrote results.csv with its own runs alone, and deleted progress.csv): made with the same settings only.
    previous = read_earlier_results(args.out)
    check_sweep_settings(parser, args, previous, {env_id: default_budget(env_id) for env_id in args.envs})
    finished = {(r.algo, r.env_id, r.seed) for r in previous if r.timesteps >= (args.budget or default_budget(r.env_id))}
    specs = []
    for env_id in args.envs:
        budget = args.budget or default_budget(env_id)
        eval_freq = args.eval_freq or max(budget // 2, 1)
        for algo in args.algos:
            for seed in args.seeds:
                if (algo, env_id, seed) in finished:
                    continue
                overrides = args.overrides if algo != "sac" else {}
                specs.append(
                    RunSpec(
                        algo,
                        env_id,
                        seed,
                        budget,
                        eval_freq,
                        args.n_eval_episodes,
                        overrides,
                        args.log_dir,
                        progress_csv=os.path.join(args.out, "progress.csv"),
                    )
                )
    os.makedirs(args.out, exist_ok=True)
    kept = [r for r in previous if (r.algo, r.env_id, r.seed) in finished]
    new_path = os.path.join(args.out, "results_new.csv")  # rewritten as runs finish: a cut-short sweep's record
    rows = run_many(specs, args.workers, csv_path=new_path, initial_rows=kept, ray_address=args.ray_address)
    write_csv(rows, os.path.join(args.out, "results.csv"))
    table = summarize(rows)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(table + "\n")
    try:
        plot(rows, os.path.join(args.out, "curves.png"))
    except ImportError:
        print("matplotlib not installed (pip install 'sb3-psmpc[plots]'): no plot written")
    print(table)


if __name__ == "__main__":
    main()
