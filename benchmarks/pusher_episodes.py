"""Per-episode returns and reward parts of a saved Pusher-v5 model on the harness's 10 evaluation episodes.

    python benchmarks/pusher_episodes.py --model <saved PSMPC model .zip> --eval-seed 1000

The episodes are the harness's for a run of seed ``--eval-seed - 1000``: the first reset seeded ``--eval-seed``, the
next ones unseeded. Prints one JSON line per episode (return, final object-to-goal distance, the episode sums of
reward_near and reward_dist) and the mean return.
"""

import argparse
import json

import gymnasium as gym
import numpy as np
import torch as th

from sb3_psmpc import PSMPC
from sb3_psmpc.compare import deterministic_episode

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--model", required=True)
parser.add_argument("--eval-seed", type=int, default=1000, help="the harness seeds a run's eval env with its seed + 1000")
args = parser.parse_args()
th.set_num_threads(1)
model = PSMPC.load(args.model, env=gym.make("Pusher-v5"), device="cpu")
env = gym.make("Pusher-v5")
rows = []
for i in range(10):
    r = deterministic_episode(model, env, seed=args.eval_seed if i == 0 else None)
    rows.append(
        {
            "episode": i,
            "return": round(r.episode_return, 2),
            "final_obj_to_goal": round(-float(r.last_info["reward_dist"]), 3),
            "near_sum": round(r.reward_parts.get("reward_near", 0.0), 2),
            "dist_sum": round(r.reward_parts.get("reward_dist", 0.0), 2),
        }
    )
    print(json.dumps(rows[-1]), flush=True)
print("mean", np.mean([r["return"] for r in rows]))
