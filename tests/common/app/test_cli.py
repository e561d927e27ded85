import subprocess
import sys

from common.app import cli


def test_help_lists_subcommands(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for name in ("run", "bench", "robot", "perception", "control"):
        assert name in out


def test_version():
    out = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0
    assert out.stdout.startswith("sightline ")


def test_unknown_subcommand_fails():
    proc = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "nonsense"], capture_output=True, text=True
    )
    assert proc.returncode != 0
