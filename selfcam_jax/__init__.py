"""selfcam_jax: frame → action. The networks, losses, data pipeline, training,
evaluation, and the policies the nightly run calls (docs/conventions.md, Public contracts)."""

from selfcam_jax.action import Action, DeadBands
from selfcam_jax.policy import Policy, load_policy

__all__ = ["Action", "DeadBands", "Policy", "load_policy"]
