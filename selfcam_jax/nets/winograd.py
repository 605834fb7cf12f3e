"""3×3 convolutions of stride 1 by Winograd's minimal filtering F(2×2, 3×3),
for inference on XLA:CPU.

A 3×3 convolution computes each 2×2 block of outputs from the 4×4 block of
input pixels under it with 36 multiplications per channel pair. Winograd's
F(2×2, 3×3) computes the same block with 16: the input block and the kernel
are each carried into a 4×4 "transformed" form (``Bᵀ d B`` and ``G g Gᵀ``,
sums and differences only), multiplied element by element, and carried back
(``Aᵀ m A``). Summed over input channels, the 16 element-wise products are
16 matrix products, (blocks × C) by (C × O), which run on every core.

The kernel's transform is done once, when a model is loaded for inference
(``winograd_params``): a ``WinogradConv`` holds its kernel in that form,
(4, 4, C, O), where ``nn.Conv`` holds (3, 3, C, O). Done on every call it
would cost more than the products save (ResNet-101 holds 18 M kernel values
in 3×3 stride-1 convolutions).

Outputs agree with the convolution to float32 rounding (relative 2e-6 on
random ResNet-sized layers). F(4×4, 3×3), which needs 36 products per 6×6
block for 16 outputs, was faster on some layers and slower on others on
this project's 2-core development machine, and rounds ten times worse.
Measured in docs/networks.md, "Inference speed on CPU".
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# Lavin & Gray's F(2×2, 3×3): input transform Bᵀ, kernel transform G, output transform Aᵀ.
INPUT_TRANSFORM = np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float64)
KERNEL_TRANSFORM = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float64)
OUTPUT_TRANSFORM = np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float64)
TILE = 4  # input pixels per block side
OUTPUTS = 2  # output pixels per block side
KERNEL = (3, 3)
TRANSFORMED = (TILE, TILE)
KERNEL_EINSUM = "ai,ijco,bj->abco"  # G g Gᵀ over an HWIO kernel


def takes_winograd(
    kernel_size: Sequence[int], strides: int | Sequence[int], kernel_dilation: int | Sequence[int], groups: int
) -> bool:
    """Whether a convolution is one that F(2×2, 3×3) computes: a 3×3 kernel,
    stride 1, no dilation, one group."""

    def ones(value: int | Sequence[int]) -> bool:
        return all(v == 1 for v in ((value,) if isinstance(value, int) else value))

    return tuple(kernel_size) == KERNEL and ones(strides) and ones(kernel_dilation) and groups == 1


def winograd_kernel(kernel: np.ndarray) -> np.ndarray:
    """An HWIO 3×3 kernel (3, 3, C, O) in transformed form ``G g Gᵀ``,
    (4, 4, C, O), computed in float64 and stored as float32."""
    kernel = np.asarray(kernel, np.float64)
    if kernel.shape[:2] != KERNEL:
        raise ValueError(f"a Winograd F(2×2, 3×3) kernel is 3×3, got shape {kernel.shape}")
    transformed = np.einsum(KERNEL_EINSUM, KERNEL_TRANSFORM, kernel, KERNEL_TRANSFORM)
    return transformed.astype(np.float32)


def _combine(parts: Sequence[jax.Array], matrix: np.ndarray) -> list[jax.Array]:
    """Row r of ``matrix`` applied to ``parts``: Σ matrix[r, i]·parts[i], one array per row.
    The coefficients are 0, ±1 and ½, so XLA fuses each into additions."""
    rows = []
    for coefficients in matrix:
        terms = [float(c) * part for c, part in zip(coefficients, parts, strict=True) if c != 0]
        total = terms[0]
        for term in terms[1:]:
            total = total + term
        rows.append(total)
    return rows


def winograd_conv(x: jax.Array, transformed: jax.Array, padding: Sequence[tuple[int, int]]) -> jax.Array:
    """The stride-1 3×3 convolution of NHWC ``x`` by the kernel whose
    transformed form is ``transformed`` (4, 4, C, O), with explicit ``padding``
    ((top, bottom), (left, right)): the same output as XLA's convolution."""
    n, height, width, channels = x.shape
    features = transformed.shape[-1]
    (top, bottom), (left, right) = padding
    out_h, out_w = height + top + bottom - 2, width + left + right - 2
    blocks_h, blocks_w = -(-out_h // OUTPUTS), -(-out_w // OUTPUTS)
    # Pad to whole blocks; the extra rows and columns' outputs are cut off at the end.
    x = jnp.pad(
        x,
        ((0, 0), (top, OUTPUTS * blocks_h + 2 - height - top), (left, OUTPUTS * blocks_w + 2 - width - left), (0, 0)),
    )
    span_h, span_w = OUTPUTS * blocks_h, OUTPUTS * blocks_w
    rows = [x[:, i : i + span_h : OUTPUTS] for i in range(TILE)]
    inputs = [
        column
        for row in _combine(rows, INPUT_TRANSFORM)
        for column in _combine([row[:, :, j : j + span_w : OUTPUTS] for j in range(TILE)], INPUT_TRANSFORM)
    ]
    blocks = jnp.stack(inputs).reshape(TILE * TILE, n * blocks_h * blocks_w, channels)
    kernels = transformed.reshape(TILE * TILE, channels, features)
    products = jnp.einsum("kpc,kco->kpo", blocks, kernels).reshape(TILE, TILE, n, blocks_h, blocks_w, features)
    out_rows = _combine([products[a] for a in range(TILE)], OUTPUT_TRANSFORM)
    outputs = [_combine([row[b] for b in range(TILE)], OUTPUT_TRANSFORM) for row in out_rows]
    # (n, blocks_h, 2, blocks_w, 2, O): each block's 2×2 outputs back in place.
    y = jnp.stack([jnp.stack(row, axis=3) for row in outputs], axis=2)
    return y.reshape(n, span_h, span_w, features)[:, :out_h, :out_w]


def _transformed_init(init: Callable[..., jax.Array]) -> Callable[..., jax.Array]:
    """An initialiser of (3, 3, C, O) kernels, giving their transformed forms."""

    def transformed(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
        kernel = init(key, (*KERNEL, *shape[2:]), dtype)
        return jnp.einsum(KERNEL_EINSUM, KERNEL_TRANSFORM, kernel, KERNEL_TRANSFORM).astype(dtype)

    return transformed


class WinogradConv(nn.Module):
    """A 3×3 stride-1 ``nn.Conv`` for inference, computed by F(2×2, 3×3). Its
    ``kernel`` is held transformed, (4, 4, C, O) (``winograd_params`` turns a
    trained net's kernels into it); ``bias`` as ``nn.Conv``'s."""

    features: int
    padding: Sequence[tuple[int, int]]
    use_bias: bool = True
    dtype: Any = jnp.float32
    kernel_init: Callable[..., jax.Array] = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        shape = (*TRANSFORMED, x.shape[-1], self.features)
        kernel = self.param("kernel", _transformed_init(self.kernel_init), shape)
        x, kernel = jnp.asarray(x, self.dtype), jnp.asarray(kernel, self.dtype)
        y = winograd_conv(x, kernel, [tuple(p) for p in self.padding])
        if self.use_bias:
            y = y + jnp.asarray(self.param("bias", nn.initializers.zeros, (self.features,)), self.dtype)
        return y


def winograd_params(params: Mapping[str, Any], shapes: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """``params`` with every 3×3 kernel that ``shapes`` (the abstract
    parameters of the net that will run them, ``jax.eval_shape`` of its
    ``init``) holds as (4, 4, C, O) put in that form; all else unchanged."""
    converted: dict[str, Any] = {}
    for name, value in params.items():
        target = shapes.get(name)
        if isinstance(value, Mapping):
            converted[name] = winograd_params(value, target or {}, f"{where}/{name}")
            continue
        have, want = tuple(np.shape(value)), tuple(getattr(target, "shape", np.shape(value)))
        if have == want:
            converted[name] = value
        elif have[:2] == KERNEL and want == (*TRANSFORMED, *have[2:]):
            converted[name] = winograd_kernel(value)
        else:
            raise ValueError(f"{where}/{name}: a parameter of shape {have} where the inference net holds {want}")
    return converted
