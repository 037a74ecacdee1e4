"""valun.cli and valun.bench: one `valun` command (`python -m valun`) with a subcommand per service/tool."""
import importlib.util
import subprocess
import sys

from conftest import REPO
from valun import bench, cli


def test_help_lists_every_subcommand():
    r = subprocess.run([sys.executable, "-m", "valun", "--help"], cwd=REPO, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0
    for name in cli.COMMANDS:
        assert f"  {name} " in r.stdout
    for name, (target, help_text) in cli.COMMANDS.items():
        mod, func = target.split(":")
        assert mod.startswith(("services.", "simulators.", "valun.")) and func and help_text
        assert importlib.util.find_spec(mod) is not None, mod


def test_unknown_command_and_bench_usage(capsys):
    assert cli.main(["no-such-command"]) == 2
    assert "unknown command" in capsys.readouterr().err
    assert bench.main([]) == 2 and bench.main(["nope"]) == 2
    assert "usage: valun bench" in capsys.readouterr().err


def test_subcommands_of_this_slice_load():
    for name in ("router", "up", "listen", "demo", "sea-sim", "gateway"):
        assert callable(cli.load(name))
