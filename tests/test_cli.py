"""The command line (cli.py): a quiet stdout, a --help that imports nothing heavy, --version,
`config show`, --config only where a preset is read, positional order, logs with time and level."""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys

import pytest

from cfgdp_jax import __version__, cli, runtime


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_help_lists_every_command_without_importing_jax_or_mujoco():
    code = ("import sys\nfrom cfgdp_jax import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit as e:\n"
            "    heavy = sorted(m for m in ('jax', 'mujoco', 'numpy', 'cv2') if m in sys.modules)\n"
            "    print('EXIT', e.code, 'HEAVY', ','.join(heavy) or '-', file=sys.stderr)\n")
    r = _python(code)
    assert "EXIT 0 HEAVY -" in r.stderr, r.stderr
    assert r.stdout.startswith("usage: cfgdp"), r.stdout[:200]
    for name in cli.COMMANDS:
        assert re.search(rf"^\s+{re.escape(name)}\s", r.stdout, re.M), name
    assert "warp" not in r.stdout


def test_version():
    r = _python("from cfgdp_jax import cli\ncli.main(['--version'])")
    assert r.returncode == 0 and r.stdout.strip() == f"cfgdp_jax {__version__}"


def test_importing_the_simulator_writes_nothing_on_stdout():
    r = _python("import cfgdp_jax.runtime as rt; rt.setup_environment(); import cfgdp_jax.sim.env")
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""  # mjx's "Failed to import warp" notice is filtered (runtime.MJX_NOTICE)


def test_filtered_stdout_drops_only_the_notice(capsys):
    with runtime.filtered_stdout():
        print("Failed to import warp: No module named 'warp'")
        print("kept line")
        print("Failed to import mujoco_warp: No module named 'warp'")
    assert capsys.readouterr().out == "kept line\n"


def _subparsers(p):
    action = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    return action.choices


def test_config_and_settings_only_on_the_commands_that_read_them():
    subs = _subparsers(cli.build_parser("*"))
    assert set(subs) == set(cli.COMMANDS)
    for name, cmd in cli.COMMANDS.items():
        opts = {o for a in subs[name]._actions for o in a.option_strings}
        dests = {a.dest for a in subs[name]._actions}
        assert ("--config" in opts) == (cmd.settings == "config"), name
        assert ("overrides" in dests) == (cmd.settings is not None), name
    with pytest.raises(SystemExit) as e:  # eval reads the run's own config: --config is refused
        cli.build_parser("eval").parse_args(["eval", "--run", "r", "--config", "tiny"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):  # probe and export take no key=value settings
        cli.build_parser("probe").parse_args(["probe", "sim.cycles=3"])
    ns = cli.build_parser("eval").parse_args(["eval", "--run", "r", "policy.lambda_max=1.5"])
    assert ns.overrides == ["policy.lambda_max=1.5"] and not hasattr(ns, "config")


def test_video_reads_the_directory_before_the_settings():
    ns = cli.build_parser("video").parse_args(["video", "runs/x", "sim.max_steps=5", "--stride", "2"])
    assert ns.dir == "runs/x" and ns.overrides == ["sim.max_steps=5"] and ns.stride == 2


def test_a_word_that_is_not_key_value_is_refused_naming_it(capsys):
    assert cli.main(["config", "show", "--config", "tiny", "runs/x"]) == 2
    assert "'runs/x': not a key=value setting" in capsys.readouterr().err


def test_config_show_prints_the_resolved_config(capsys):
    assert cli.main(["config", "show", "--config", "tiny", "train.num_steps=7"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["name"] == "tiny" and d["train"]["num_steps"] == 7 and d["policy"]["name"] == "cfgdp"
    assert cli.main(["config", "show", "--config", "cpu", "--policy", "act"]) == 0
    act = json.loads(capsys.readouterr().out)
    assert act["policy"]["name"] == "act" and act["train"]["num_steps"] == 8000  # act's own preset
    assert cli.main(["config", "show", "train.bogus=1"]) == 2
    assert "train.bogus" in capsys.readouterr().err


def test_train_help_lists_the_config_sections(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    out = capsys.readouterr().out
    for section, field in (("sim", "cycles"), ("data", "num_episodes"), ("policy", "lambda_max"),
                           ("train", "num_steps"), ("act", "kl_weight")):
        assert re.search(rf"^\s+{section}: .*", out, re.M), section
        assert field in out, field


def test_logs_carry_time_and_level_and_follow_log_level(capsys):
    try:
        cli.setup_logging("info")
        logging.getLogger("cfgdp_jax.some.module").info("hello")
        logging.getLogger("cfgdp_jax.some.module").debug("hidden")
        err = capsys.readouterr()
        assert err.out == ""
        assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d INFO cfgdp_jax\.some\.module: hello\n", err.err), err.err
        cli.setup_logging("warning")
        logging.getLogger("cfgdp_jax.x").info("quiet")
        logging.getLogger("cfgdp_jax.x").warning("loud")
        err = capsys.readouterr().err
        assert "quiet" not in err and "WARNING cfgdp_jax.x: loud" in err
        ours = [h for h in logging.getLogger("cfgdp_jax").handlers if getattr(h, "_cfgdp", False)]
        assert len(ours) == 1  # set up twice, one handler
        assert not logging.getLogger("cfgdp_jax").propagate  # never twice, whatever the root logger has
    finally:
        cli.reset_logging()
    assert logging.getLogger("cfgdp_jax").propagate and not [
        h for h in logging.getLogger("cfgdp_jax").handlers if getattr(h, "_cfgdp", False)]


def test_log_level_goes_before_or_after_the_command():
    for argv in (["--log-level", "debug", "config", "show"], ["config", "show", "--log-level", "DEBUG"]):
        assert cli.build_parser("config").parse_args(argv).log_level == "debug"
    assert cli.build_parser("config").parse_args(["config", "show"]).log_level == "info"


def test_make_video_passes_the_run_then_the_settings():
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    r = subprocess.run(["make", "-n", "-s", "video", "RUN=runs/x", "ARGS=sim.max_steps=5 --stride 2"], cwd=root,
                       capture_output=True, text=True, timeout=60)
    line = next(ln for ln in r.stdout.splitlines() if " video " in ln)
    argv = line.split()[line.split().index("video"):]
    ns = cli.build_parser("video").parse_args(argv)
    assert ns.dir == "runs/x" and ns.overrides == ["sim.max_steps=5"] and ns.stride == 2
