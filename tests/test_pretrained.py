"""torchvision-format import: numerical parity against PyTorch
forward passes of the same weights (max abs difference < 1e-4, float32), the
4-channel stem, files (.pth, .safetensors) and bad input."""

from __future__ import annotations

import jax
import numpy as np
import pytest
import torch

from selfcam_jax.binning import BinSpec
from selfcam_jax.nets import SaliencyAugmentedNet, build_frame_to_action, build_saliency, init_variables
from selfcam_jax.nets import torch_reference as reference
from selfcam_jax.pretrained import export_state_dict, import_state_dict, load_pretrained, load_state_dict_file
from validation.problems import BadInput

TOLERANCE = 1e-4
SIZE = 64
SIZES = BinSpec().num_classes()


def randomise_batchnorm(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Running statistics and affine terms far from 0/1, so evaluation-mode
    BatchNorm is really tested (fresh ones are the identity)."""
    generator = torch.Generator().manual_seed(seed)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            shape = module.running_mean.shape
            module.running_mean.copy_(torch.rand(shape, generator=generator) - 0.5)
            module.running_var.copy_(torch.rand(shape, generator=generator) + 0.5)
            module.weight.data.copy_(torch.rand(shape, generator=generator) + 0.5)
            module.bias.data.copy_(torch.rand(shape, generator=generator) * 0.4 - 0.2)
    return model.eval()


def torch_twin(arch: str, in_channels: int, width: float = 1.0) -> torch.nn.Module:
    torch.manual_seed(0)
    if arch == "mobilenet_v2":
        model = reference.MobileNetV2(in_channels, SIZES, width=width)
    else:
        model = reference.ResNet(arch, in_channels, SIZES, width=width)
    return randomise_batchnorm(model)


def state_of(model: torch.nn.Module) -> dict[str, np.ndarray]:
    return {key: value.detach().numpy() for key, value in model.state_dict().items()}


def images(channels: int, count: int = 2, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(count, SIZE, SIZE, channels)).astype(np.float32)


def torch_outputs(model: torch.nn.Module, x: np.ndarray) -> dict[str, np.ndarray]:
    with torch.no_grad():
        outputs = model(torch.from_numpy(x.transpose(0, 3, 1, 2).copy()))
    return {name: value.numpy() for name, value in outputs.items()}


def max_difference(flax_outputs, torch_outputs_) -> float:
    return max(float(np.abs(np.asarray(flax_outputs[n]) - torch_outputs_[n]).max()) for n in torch_outputs_)


def template(model, in_channels: int) -> dict:
    """Zero variables of the right shapes (nothing compiled), for imports that
    replace every tensor."""
    x = jax.ShapeDtypeStruct((1, SIZE, SIZE, in_channels), np.float32)
    shapes = jax.eval_shape(lambda k, x: model.init(k, x), jax.random.key(0), x)
    return jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), shapes)


def check_parity(arch: str, in_channels: int = 4, width: float = 1.0) -> None:
    twin = torch_twin(arch, in_channels, width)
    net = build_frame_to_action(arch, in_channels, width=width)
    variables, report = import_state_dict(net, template(net, in_channels), state_of(twin))
    assert report.fresh == () and not report.stem_expanded
    x = images(in_channels)
    outputs = jax.jit(net.apply)(variables, x)
    assert max_difference(outputs, torch_outputs(twin, x)) < TOLERANCE


@pytest.mark.parametrize("arch", ["resnet18", "mobilenet_v2"])
def test_parity_full_width(arch):
    check_parity(arch)


def test_parity_bottleneck_resnet50_narrow():
    check_parity("resnet50", width=0.25)


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["resnet34", "resnet50", "resnet101", "resnet152"])
def test_parity_deep_resnets(arch):
    check_parity(arch)


def torchvision_style(state: dict[str, np.ndarray], features: int) -> dict[str, np.ndarray]:
    """A plain ImageNet state dict: no action heads, a 1000-way classifier."""
    plain = {k: v for k, v in state.items() if not k.startswith("heads.")}
    plain["fc.weight"] = np.zeros((1000, features), np.float32)
    plain["fc.bias"] = np.zeros(1000, np.float32)
    return plain


def test_rgb_weights_in_a_four_channel_net_ignore_the_saliency_channel():
    rgb_twin = torch_twin("resnet18", 3, width=0.25)
    net = build_frame_to_action("resnet18", 4, width=0.25)
    fresh = init_variables(net, jax.random.key(1), 4, SIZE)
    variables, report = import_state_dict(net, fresh, torchvision_style(state_of(rgb_twin), 128))
    assert report.stem_expanded and report.fresh == ("heads",)
    assert "fc.weight" in report.ignored
    np.testing.assert_array_equal(
        variables["params"]["heads"]["pan_dir"]["kernel"], fresh["params"]["heads"]["pan_dir"]["kernel"]
    )
    # Give the torch twin the Flax net's fresh heads, then compare: with the
    # saliency slice at zero the 4-channel net computes the RGB net exactly.
    exported = export_state_dict(net, variables)
    rgb_twin.load_state_dict(
        {k: torch.from_numpy(v.copy()) for k, v in exported.items() if k.startswith("heads.")}, strict=False
    )
    x = images(4)
    assert max_difference(jax.jit(net.apply)(variables, x), torch_outputs(rgb_twin, x[..., :3])) < TOLERANCE


def test_mobilenet_stem_is_expanded_too():
    rgb = state_of(torch_twin("mobilenet_v2", 3, width=0.25))
    net = build_frame_to_action("mobilenet_v2", 4, width=0.25)
    plain = {k: v for k, v in rgb.items() if not k.startswith("heads.")}
    plain |= {
        "classifier.1.weight": np.zeros((1000, 1280), np.float32),
        "classifier.1.bias": np.zeros(1000, np.float32),
    }
    variables, report = import_state_dict(net, template(net, 4), plain)
    assert report.stem_expanded and report.fresh == ("heads",)
    kernel = variables["params"]["features_0"]["conv"]["kernel"]  # (3, 3, 4, out)
    np.testing.assert_array_equal(kernel[:, :, :3], rgb["features.0.0.weight"].transpose(2, 3, 1, 0))
    assert not kernel[:, :, 3].any()


def test_mean_saliency_init():
    rgb = state_of(torch_twin("resnet18", 3, width=0.125))
    net = build_frame_to_action("resnet18", 4, width=0.125)
    variables, _ = import_state_dict(net, template(net, 4), rgb, saliency_init="mean")
    kernel = variables["params"]["backbone"]["conv1"]["kernel"]  # (7, 7, 4, out)
    np.testing.assert_allclose(kernel[:, :, 3], kernel[:, :, :3].mean(axis=2), rtol=1e-6)
    with pytest.raises(ValueError, match="saliency_init"):
        import_state_dict(net, variables, rgb, saliency_init="random")


@pytest.fixture(scope="module")
def tiny():
    twin = torch_twin("resnet18", 4, width=0.125)
    net = build_frame_to_action("resnet18", 4, width=0.125)
    return twin, net, template(net, 4)


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_files_import_like_the_state_dict(tiny, tmp_path, suffix):
    twin, net, fresh = tiny
    path = tmp_path / f"weights{suffix}"
    if suffix == ".pth":
        torch.save({"state_dict": twin.state_dict()}, path)  # a wrapped checkpoint
    else:
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in twin.state_dict().items()}, str(path))
    from_file, _ = load_pretrained(net, fresh, path)
    from_dict, _ = import_state_dict(net, fresh, state_of(twin))
    for a, b in zip(jax.tree.leaves(from_file), jax.tree.leaves(from_dict)):
        np.testing.assert_array_equal(a, b)


def test_export_round_trips(tiny):
    twin, net, fresh = tiny
    variables, _ = import_state_dict(net, fresh, state_of(twin))
    exported = export_state_dict(net, variables)
    original = state_of(twin)
    assert set(exported) == {k for k in original if not k.endswith("num_batches_tracked")}
    for key, value in exported.items():
        np.testing.assert_array_equal(value, original[key], err_msg=key)


def test_wrong_architecture_names_every_key(tiny):
    _, net, fresh = tiny
    deeper = state_of(torch_twin("resnet34", 4, width=0.125))
    with pytest.raises(BadInput) as raised:
        import_state_dict(net, fresh, deeper, source="r34.pth")
    text = str(raised.value)
    assert "r34.pth" in text and "layer1.2.conv1.weight: not a tensor of this model" in text


def test_wrong_width_is_a_shape_problem(tiny):
    _, net, fresh = tiny
    wider = state_of(torch_twin("resnet18", 4, width=0.25))
    with pytest.raises(BadInput, match=r"conv1.weight: shape \(16, 4, 7, 7\) does not fit"):
        import_state_dict(net, fresh, wider)


def test_bad_files(tmp_path):
    with pytest.raises(BadInput, match="no such file"):
        load_state_dict_file(tmp_path / "absent.pth")
    (tmp_path / "weights.h5").write_bytes(b"\x89HDF")
    with pytest.raises(BadInput, match="unknown extension"):
        load_state_dict_file(tmp_path / "weights.h5")
    (tmp_path / "broken.pth").write_bytes(b"not a zip file")
    with pytest.raises(BadInput, match="not a readable PyTorch state dict"):
        load_state_dict_file(tmp_path / "broken.pth")


def test_torchvision_resnet_initialises_the_saliency_backbone():
    resnet = torch_twin("resnet18", 3, width=0.25)
    plain = torchvision_style(state_of(resnet), 128)
    saliency = build_saliency("resnet18", 0.25)
    fresh = template(saliency, 3)
    variables, report = import_state_dict(saliency, fresh, plain)
    assert report.fresh == ("decoder",) and "fc.weight" in report.ignored
    np.testing.assert_array_equal(
        variables["params"]["encoder"]["layer2_0"]["conv1"]["kernel"],
        plain["layer2.0.conv1.weight"].transpose(2, 3, 1, 0),
    )
    np.testing.assert_array_equal(variables["batch_stats"]["encoder"]["bn1"]["var"], plain["bn1.running_var"])


def saliency_step_twins() -> tuple[SaliencyAugmentedNet, dict, torch.nn.Module]:
    """PFA-ResNet-18 + ResNet-18 (narrow) in Flax, its variables, and the
    PyTorch twin of the same weights."""
    torch.manual_seed(0)
    saliency_twin = randomise_batchnorm(reference.PFA("resnet18", 0.25), seed=1)
    network_twin = torch_twin("resnet18", 4, width=0.125)
    saliency, net = build_saliency("resnet18", 0.25), build_frame_to_action("resnet18", 4, width=0.125)
    variables = {
        "saliency": import_state_dict(saliency, template(saliency, 3), state_of(saliency_twin))[0],
        "network": import_state_dict(net, template(net, 4), state_of(network_twin))[0],
    }
    return SaliencyAugmentedNet(net, saliency), variables, reference.SaliencyAugmented(network_twin, saliency_twin)


def test_saliency_pipeline_parity():
    """The PFA net and the whole saliency-augmented step (Caffe centring,
    sigmoid, 1 % threshold, 4th channel) against the PyTorch twin."""
    model, variables, twin = saliency_step_twins()
    frames = np.random.default_rng(3).integers(0, 256, (2, SIZE, SIZE, 3)).astype(np.float32)
    outputs, produced = jax.jit(model.apply)(variables, frames)
    twin = twin.eval()
    with torch.no_grad():
        expected, expected_produced = twin(torch.from_numpy(frames.transpose(0, 3, 1, 2).copy()))
    assert produced.tolist() == expected_produced.tolist()
    assert max_difference(outputs, {k: v.numpy() for k, v in expected.items()}) < TOLERANCE
