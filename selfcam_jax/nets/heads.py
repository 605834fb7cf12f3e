"""The six heads on the pooled backbone feature (docs/conventions.md, Bins and heads): pan/tilt/zoom
direction (3 classes each) and pan/tilt/zoom magnitude (bins, or one scalar in
the regression variant)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from selfcam_jax.binning import HEAD_NAMES, MAGNITUDE_HEADS, BinSpec


def head_sizes(head_kind: str, bins: BinSpec) -> tuple[tuple[str, int], ...]:
    """(name, output width) for each head, in a fixed order (hashable, so it
    can be a module field)."""
    sizes = bins.num_classes(head_kind)
    return tuple((name, sizes[name]) for name in HEAD_NAMES)


class ActionHeads(nn.Module):
    """One Dense layer per head. Outputs float32 whatever the compute dtype, so
    losses and argmax see full precision. Regression magnitudes come out as
    shape (N,), everything else as (N, classes)."""

    sizes: tuple[tuple[str, int], ...]
    regression: bool = False

    @nn.compact
    def __call__(self, features: jax.Array) -> dict[str, jax.Array]:
        outputs = {}
        for name, size in self.sizes:
            out = nn.Dense(size, dtype=jnp.float32, name=name)(features.astype(jnp.float32))
            if self.regression and name in MAGNITUDE_HEADS:
                out = out[:, 0]
            outputs[name] = out
        return outputs
