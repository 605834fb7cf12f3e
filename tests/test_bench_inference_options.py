"""The compiler options of inference forward passes
(selfcam_jax.nets.inference_compiler_options): each path the choice can take
compiles and computes what XLA's defaults compute, on this CPU and with XLA's
own code held to an older instruction set (SSE4.2: no AVX, AVX2 or FMA)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from selfcam_jax import nets
from selfcam_jax.fold import fold_model
from selfcam_jax.nets import SaliencyAugmentedNet, build_frame_to_action, inference_compiler_options
from tests.test_fold import random_variables

SIZE = 32


@pytest.fixture(scope="module")
def folded_resnet():
    net = build_frame_to_action("resnet50", 3, width=1 / 16)
    model, variables = fold_model(SaliencyAugmentedNet(net), {"network": random_variables(net, 3, 0)})
    frames = np.random.default_rng(0).integers(0, 256, (1, SIZE, SIZE, 3)).astype(np.float32)
    lowered = jax.jit(model.apply).lower(variables, frames)
    expected = jax.tree.map(np.asarray, lowered.compile()(variables, frames)[0])
    return lowered, variables, frames, expected


def test_on_cpu_the_convolutions_go_to_ynnpack():
    assert jax.default_backend() == "cpu"
    assert inference_compiler_options() == nets.CPU_INFERENCE_COMPILER_OPTIONS


def test_other_backends_compile_with_their_defaults(monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert inference_compiler_options() == {}


@pytest.mark.parametrize("isa", [None, "SSE4_2"])
def test_the_options_keep_the_outputs(folded_resnet, isa):
    lowered, variables, frames, expected = folded_resnet
    options = {**inference_compiler_options(), **({} if isa is None else {"xla_cpu_max_isa": isa})}
    compiled = lowered.compile(options)
    assert '"__ynn_fusion"' in compiled.as_text()  # the convolutions run in YNNPACK
    outputs = compiled(variables, frames)[0]
    for name, value in expected.items():
        np.testing.assert_allclose(np.asarray(outputs[name]), value, rtol=1e-4, atol=1e-4 * np.abs(value).max())
