"""Train PSMPC with distillation, export the actor alone, then to ONNX, and check ONNX == torch.

    python examples/export_actor_onnx.py --steps 1200 --out runs/actor

The ONNX graph is checked with ``onnx.reference.ReferenceEvaluator`` (pure Python, no onnxruntime needed).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch as th

from sb3_psmpc import PSMPC, load_hyperparams
from sb3_psmpc.policies import ActorPolicy


class DeterministicActor(th.nn.Module):
    """The actor's deterministic action as a plain ``obs -> action`` module for export."""

    def __init__(self, actor: ActorPolicy) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.actor(obs, deterministic=True)


def export_onnx(actor: ActorPolicy, path: str) -> float:
    """Write ``path`` and return the max |ONNX - torch| over random observations."""
    import onnx
    from onnx.reference import ReferenceEvaluator

    # On the CPU: the example inputs and the comparison below are CPU tensors, and an actor loaded on CUDA failed.
    module = DeterministicActor(actor.to("cpu")).eval()
    assert actor.observation_space.shape is not None  # a Box: ActorPolicy takes no other space
    obs_dim = actor.observation_space.shape[0]
    example = th.zeros(1, obs_dim)
    batch = th.export.Dim("batch", min=1)
    # One file: torch's default writes the weights to a second one (path + ".data"), without which a copy of the
    # .onnx alone does not load.
    th.onnx.export(
        module,
        (example,),
        path,
        input_names=["obs"],
        output_names=["action"],
        dynamic_shapes={"obs": {0: batch}},
        external_data=False,
    )
    onnx.checker.check_model(onnx.load(path))
    obs = np.random.default_rng(0).uniform(-1, 1, size=(64, obs_dim)).astype(np.float32)
    (onnx_action,) = ReferenceEvaluator(path).run(None, {"obs": obs})
    with th.no_grad():
        torch_action = module(th.as_tensor(obs)).numpy()
    return float(np.abs(onnx_action - torch_action).max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--out", default="runs/actor")
    parser.add_argument("--overrides", default="{}", help="JSON kwargs for PSMPC")
    args = parser.parse_args()
    import json

    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    overrides = json.loads(args.overrides)
    if not isinstance(overrides, dict) or overrides.get("distill", True) is not True:
        parser.error(f"--overrides must be a JSON object of PSMPC keyword arguments (distill stays on), got {args.overrides}")
    os.makedirs(args.out, exist_ok=True)
    kwargs = {**load_hyperparams(args.env), **overrides, "distill": True}
    model = PSMPC("MlpPolicy", args.env, seed=0, **kwargs)
    model.learn(args.steps)
    if model._actor_fits == 0:  # an untrained actor exported and checked read as a success
        parser.error(
            f"the actor was not fitted in {args.steps} steps (it is first fitted after an MPC episode): pass more --steps"
        )
    actor_path = os.path.join(args.out, "actor.pt")
    model.export_actor(actor_path)
    actor = ActorPolicy.load(actor_path, device="cpu")
    error = export_onnx(actor, os.path.join(args.out, "actor.onnx"))
    print(f"exported {actor_path} and actor.onnx (one file); max |onnx - torch| = {error:.2e}")
    assert error < 1e-5, "ONNX output differs from torch"


if __name__ == "__main__":
    main()
