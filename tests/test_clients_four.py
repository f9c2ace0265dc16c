"""Clients IV (issue 52): what a user of Gymnasium and of the command line meets."""

from __future__ import annotations

import gymnasium as gym
import pytest

import avmc
from avmc.envs.config import EnvConfig
from avmc.envs.reach import ReachEnv
from avmc.errors import InputError


def test_the_config_positionally_and_nodes_as_the_command_line_says():
    """Clients IV item 9: ReachEnv(EnvConfig(...)) and gym.make(..., nodes="E")."""
    env = ReachEnv(EnvConfig(configuration="E"))
    assert env.config.configuration == "E" and env.render_mode is None
    assert gym.make(avmc.ENV_ID, nodes="6-E").unwrapped.config.configuration == "6-E"
    with pytest.raises(InputError, match="configuration= or nodes="):
        ReachEnv(nodes="E", configuration="E")


def test_bare_avmc_lists_its_commands(capsys):
    """Clients IV item 12: `avmc` alone names the commands (exit 2, as any usage error)."""
    from avmc.cli import main

    assert main([]) == 2
    err = capsys.readouterr().err
    for command in ("train", "eval", "reproduce", "advise", "certify"):
        assert command in err


def test_every_command_help_opens_with_what_it_does(capsys):
    """Clients IV item 12: `avmc eval --help` has a description line, as every command."""
    from avmc.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    assert all(p.description for p in commands.values())
    assert commands["eval"].description.startswith("Evaluate a controller")


def test_dir_avmc_lists_the_api_not_its_imports():
    """Clients IV item 12: no import_module, register or registry in dir(avmc)."""
    names = set(dir(avmc))
    assert {"ReachEnv", "EnvConfig", "LyapunovPPO", "ENV_ID"} <= names
    assert not {"import_module", "register", "registry"} & names
