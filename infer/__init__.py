"""Exported inference: one `.wh0` artifact, a jax + numpy runtime, the grasp prior, a policy server and client.

    wh0 export --run RUN_DIR [--step N] --out policy.wh0      # export.py (needs the training stack)
    policy = wh0_jax.infer.load("policy.wh0")                  # runtime.py: jax + numpy + tokenizers only
    actions = policy(image, "pick up the cup", fov, state, hand="right")   # [16, 102], physical units
    actions = policy.batch(images, instructions, fovs, states)            # [b, 16, 102]
    q = policy.inspire(actions, hand="right")                  # [16, 6] Inspire joint commands, within limits
    wh0 serve policy.wh0 --port 8000                           # serve.py; PolicyClient("ws://127.0.0.1:8000")

Importing this package loads neither flax, optax, orbax, grain nor the training code; `export` does, on use.
"""
from wh0_jax.infer.artifact import FORMAT, FORMAT_VERSION, ArtifactError
from wh0_jax.infer.client import PolicyClient
from wh0_jax.infer.prior import GraspPrior
from wh0_jax.infer.runtime import InputError, Policy, load

__all__ = ["ArtifactError", "FORMAT", "FORMAT_VERSION", "GraspPrior", "InputError", "Policy", "PolicyClient", "load"]
