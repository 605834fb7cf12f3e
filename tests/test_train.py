"""Training: presets are checked, the lr schedule, a tiny two-stage run that
writes everything a run folder holds, kill-and-resume, and 2-device data
parallel training matching 1 device on the same global batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest
from tiny_dataset import make_dataset, tiny_config

from selfcam_jax.config import config_from_toml_text, config_to_toml, load_config
from selfcam_jax.train import RunOptions, lr_schedule, train
from validation.problems import BadInput

REPO = Path(__file__).resolve().parents[1]
PRESETS = sorted((REPO / "configs" / "train").rglob("*.toml"))


@pytest.fixture(scope="module")
def labels(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("tiny"), objects=6, views=4, test_objects=1)


def test_every_preset_loads():
    assert len(PRESETS) >= 9
    for preset in PRESETS:
        config = load_config(preset)
        assert config_from_toml_text(config_to_toml(config), preset) == config


def test_bad_presets_name_every_problem(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[data]\nimage_size = -3\nbatchsize = 4\n\n[network]\narch = "resnet9"\n\n[extra]\n')
    with pytest.raises(BadInput) as raised:
        load_config(path)
    text = "\n".join(str(p) for p in raised.value.problems)
    assert f"{path}:2: [data] image_size = -3: must be greater than 0" in text
    assert "[data] batchsize = 4: unknown key" in text
    assert f"{path}:6: [network] arch = 'resnet9': must be one of" in text
    assert "unknown section [extra]" in text


def test_lr_drops_tenfold_at_half_the_epochs():
    schedule = lr_schedule(1e-3, epochs=20, steps_per_epoch=10, decay_at=0.5, decay=0.1)
    assert float(schedule(99)) == pytest.approx(1e-3)
    assert float(schedule(100)) == pytest.approx(1e-4)


def leaves(folder: Path):
    from selfcam_jax.checkpoint import load_variables

    return jax.tree.leaves(load_variables(folder))


@pytest.mark.slow
def test_two_stage_run_writes_the_run_folder_and_loads_as_a_policy(tmp_path, labels):
    from selfcam_jax.learned import LearnedPolicy

    run = tmp_path / "run"
    description = train(tiny_config(tmp_path, labels, saliency=True, epochs=1), run, RunOptions(quiet=True))
    for name in ("config.toml", "model.json", "metrics.csv", "metrics.json", "curves.png"):
        assert (run / name).is_file(), name
    history = json.loads((run / "metrics.json").read_text())
    assert [r["stage"] for r in history] == ["saliency", "action"]
    assert description["in_channels"] == 4 and description["best_epoch"] == 1
    policy = LearnedPolicy.from_checkpoint(run)
    action = policy(np.zeros((50, 70, 3), np.uint8))
    assert action.pan_dir in (-1, 0, 1) and isinstance(action.dz, int)
    assert policy.analyse(np.zeros((9, 13, 3), np.uint8)).saliency.shape == (32, 32)


@pytest.mark.slow
def test_a_vegetation_run_trains_no_saliency_net_and_its_policy_sees_the_vegetation_map(tmp_path, labels):
    from selfcam_jax.checkpoint import load_variables
    from selfcam_jax.learned import LearnedPolicy
    from selfcam_jax.nets.pipeline import vegetation_maps

    config = tiny_config(tmp_path, labels, epochs=1).with_changes(saliency={"enabled": True, "source": "vegetation"})
    run = tmp_path / "run"
    description = train(config, run, RunOptions(quiet=True))
    assert [r["stage"] for r in json.loads((run / "metrics.json").read_text())] == ["action"]
    assert description["in_channels"] == 4 and description["saliency"]["source"] == "vegetation"
    assert set(load_variables(run / "model")) == {"network"}
    policy = LearnedPolicy.from_checkpoint(run)
    frame = np.full((40, 60, 3), 90, np.uint8)
    frame[10:30, 20:40] = (40, 200, 50)  # a green leaf on grey
    seen = policy.analyse(frame).saliency
    expected, produced = vegetation_maps(np.asarray([cv2.resize(frame, (32, 32), interpolation=cv2.INTER_AREA)]))
    assert bool(produced[0])
    np.testing.assert_allclose(seen, np.asarray(expected)[0, ..., 0], atol=1e-6)


def shrunk(preset: Path, labels: Path):
    """A preset with its architecture, heads and saliency choice kept and
    everything else made tiny: 32 px, 1/16 width, one epoch per stage, its own
    saliency stage, no downloaded weights."""
    return load_config(preset).with_changes(
        data={"labels": str(labels), "image_size": 32, "batch_size": 4, "workers": 1},
        saliency={"width": 0.0625, "epochs": 1, "batch_size": 4, "pretrained": "", "from_run": ""},
        network={"width": 0.0625, "pretrained": ""},
        train={"epochs": 1, "dtype": "float32"},
    )


def distinct_presets() -> list[Path]:
    """One preset per distinct shrunk model (arch, heads, no saliency or its
    source, pooling; the PFA backbones have tests of their own in test_nets)."""
    seen: dict[tuple, Path] = {}
    for preset in PRESETS:
        config = load_config(preset)
        saliency = config.saliency.enabled and config.saliency.source
        key = (config.network.arch, config.network.head_kind, saliency, config.network.pool)
        seen.setdefault(key, preset)
    return list(seen.values())


@pytest.mark.slow
@pytest.mark.parametrize("preset", distinct_presets(), ids=lambda p: str(p.relative_to(REPO / "configs" / "train")))
def test_every_preset_trains_on_a_tiny_data_set(preset, tmp_path, labels):
    config = shrunk(preset, labels)
    description = train(config, tmp_path / "run", RunOptions(quiet=True))
    assert description["arch"] == config.network.arch
    assert description["head_kind"] == config.network.head_kind
    assert description["pool"] == config.network.pool
    assert (description["saliency"] is not None) == config.saliency.enabled
    assert description["in_channels"] == (4 if config.saliency.enabled else 3)


@pytest.mark.slow
def test_killed_and_restarted_run_ends_where_an_uninterrupted_one_does(tmp_path, labels):
    config = tiny_config(tmp_path, labels, epochs=3)
    train(config, tmp_path / "whole", RunOptions(quiet=True))
    assert train(config, tmp_path / "killed", RunOptions(quiet=True, stop_after_epochs=1)) == {}
    train(config, tmp_path / "killed", RunOptions(quiet=True))  # resumes after epoch 1
    whole = json.loads((tmp_path / "whole" / "metrics.json").read_text())
    resumed = json.loads((tmp_path / "killed" / "metrics.json").read_text())
    assert [r["epoch"] for r in resumed] == [1, 2, 3]
    for a, b in zip(whole, resumed):
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-4)
        assert a["val_model_accuracy"] == pytest.approx(b["val_model_accuracy"])
    for a, b in zip(leaves(tmp_path / "whole" / "model"), leaves(tmp_path / "killed" / "model")):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_a_run_folder_refuses_another_config(tmp_path, labels):
    from selfcam_jax.train import prepare_run_folder

    prepare_run_folder(tmp_path / "run", tiny_config(tmp_path, labels, epochs=2))
    with pytest.raises(BadInput, match="another config"):
        prepare_run_folder(tmp_path / "run", tiny_config(tmp_path, labels, epochs=3))


DEVICE_RUN = textwrap.dedent("""
    import sys, json, jax, numpy as np
    sys.path.insert(0, {tests!r})
    from selfcam_jax import losses
    from selfcam_jax.binning import BinSpec
    from selfcam_jax.config import load_config
    from selfcam_jax.data import Batches
    from selfcam_jax.nets import SaliencyAugmentedNet, init_variables
    from selfcam_jax.placement import Placement
    from selfcam_jax.train import RunOptions, action_steps, build_models, new_state, pipeline_for, sgd, split_data
    assert len(jax.devices()) == {devices}, jax.devices()
    config = load_config({config!r})
    placement, bins = Placement.all_devices(), BinSpec()
    train, _ = split_data(config, RunOptions())
    batches = Batches(train, pipeline_for(config, config.data.batch_size, bins), epoch=1)
    _, network = build_models(config, bins)
    model = SaliencyAugmentedNet(network, None)
    optimizer = sgd(0.05, 0.5, 2, len(batches), 0.5, 0.1)
    state = placement.put_state(new_state(init_variables(network, jax.random.key(0), 3, 32), optimizer))
    step, _ = action_steps(model, optimizer, "classification", losses.class_weights(*batches.labels()), bins)
    found = []
    for number, local in zip(range(2), batches):
        batch = placement.put_batch(local)
        if number == 0:
            found.append(len(batch["frames"].sharding.device_set))
        state, loss = step(state, None, batch, jax.random.key(1))
        found.append(float(loss))
    found.append(float(sum(np.abs(np.asarray(x)).sum() for x in jax.tree.leaves(state.params))))
    print(json.dumps(found))
""")


@pytest.mark.slow
def test_two_devices_train_like_one_on_the_same_global_batch(tmp_path, labels):
    """Two train steps on the same global batches: the batch split over 2
    devices (BatchNorm statistics still over the whole batch) gives the same
    losses and parameters as 1 device, to float rounding. (Over many steps the
    rounding differences grow, as between any two summation orders.)"""
    config = tiny_config(tmp_path, labels, epochs=1)
    assert config.data.batch_size % 2 == 0
    found = {}
    for devices in (1, 2):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "JAX_PLATFORMS": "cpu"}
        script = DEVICE_RUN.format(tests=str(REPO / "tests"), devices=devices, config=str(tmp_path / "tiny.toml"))
        done = subprocess.run(
            [sys.executable, "-c", script], env=env, cwd=REPO, capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, done.stderr[-3000:]
        found[devices] = json.loads(done.stdout.strip().splitlines()[-1])
    assert found[1][0] == 1 and found[2][0] == 2  # the batch really was split over 2 devices
    assert found[2][1:] == pytest.approx(found[1][1:], rel=1e-5)


@pytest.mark.slow
def test_ship_model_swaps_in_a_run_with_its_recipe_and_reports(tmp_path, labels):
    import importlib.util

    spec = importlib.util.spec_from_file_location("ship_model", REPO / "scripts" / "ship_model.py")
    ship_model = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ship_model)
    import shutil

    from selfcam_jax import load_policy

    data = tmp_path / "data"
    shutil.copytree(labels.parent, data)
    labels = data / labels.name
    (data / "recipe.json").write_text(json.dumps({"images": 48, "width": 96, "height": 54, "seed": 0, "scenes": []}))
    run = tmp_path / "run"
    train(tiny_config(tmp_path, labels, epochs=1), run, RunOptions(quiet=True))
    into = tmp_path / "shipped"
    (into / "model").mkdir(parents=True)  # an older model, replaced whole
    ship_model.main([str(run), "--data", str(data), "--eval", f"{labels}:test", "--into", str(into)])
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("shipped")) == ["shipped"]
    recipe = json.loads((into / "recipe.json").read_text())
    assert recipe["seed"] == 0 and recipe["commands"][0].startswith("selfcam synth --out")
    report = json.loads((into / "eval-data.json").read_text())
    assert report["model"]["subset"] == "test"
    assert load_policy(into).model_id == json.loads((run / "model.json").read_text())["model_id"]
