"""Every command answers --help, as docs/conventions.md ("Public contracts") promises."""

from __future__ import annotations

import pytest

from scheduler.cli import COMMAND_MODULES, main

PUBLIC_COMMANDS = {
    "night",
    "roster",
    "schedule",
    "rig",
    "calibrate",
    "collect",
    "label",
    "review",
    "synth",
    "train",
    "eval",
    "predict",
    "bench",
    "report",
}


def test_every_public_command_is_registered_once():
    names = [module.rsplit(".", 1)[1] for module in COMMAND_MODULES]
    assert len(names) == len(set(names))
    assert PUBLIC_COMMANDS <= set(names)


@pytest.mark.parametrize("argv", [[]] + [[name] for name in sorted(PUBLIC_COMMANDS)])
def test_help_answers(argv, capsys):
    with pytest.raises(SystemExit) as done:
        main(argv + ["--help"])
    assert done.value.code == 0
    assert "usage: selfcam" in capsys.readouterr().out


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as done:
        main(["night", "--day", "seven"])
    assert done.value.code == 2


def test_a_command_loads_only_its_own_module():
    """`selfcam roster list` must not pay for importing JAX."""
    import subprocess
    import sys

    code = (
        "import sys; from scheduler.cli import main\n"
        "try:\n    main(['roster', '--help'])\nexcept SystemExit:\n    pass\n"
        "print('jax' in sys.modules, 'scheduler.commands.night' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split()[-2:] == ["False", "False"]
