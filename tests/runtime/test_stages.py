"""Stages describe themselves: a module with a SPEC is found, registered and given its CLI options; a helper
module beside it is never imported."""

import argparse
import sys
from dataclasses import dataclass

import pytest

from cnos_runtime.descriptors import DESCRIPTORS
from cnos_runtime.errors import CnosError
from cnos_runtime.proposals import PROPOSERS
from cnos_runtime.scoring import SCORERS
from cnos_runtime.stages import Option, StageSpec, add_options, describe_config, discover
from cnos_runtime.weights import CHECKPOINTS

STAGE = '''
from dataclasses import dataclass
from cnos_runtime.stages import Checkpoint, Option, StageSpec

@dataclass(frozen=True)
class MineConfig:
    model_type: str = "small"
    fast: bool = False

def build(weights=None, device="cpu", config=None):
    return ("built", config)

SPEC = StageSpec(name="mine", build=build, config=MineConfig, needs_depth=True,
                 checkpoints={"mine_small": Checkpoint("mine.pt", "https://example.invalid/mine.pt", "0" * 64)},
                 options=(Option("--mine-model", "model_type", "which model", ("small", "large")),
                          Option("--mine-fast", "fast", "go fast")))
'''


def test_a_new_stage_is_its_module(tmp_path, monkeypatch):
    package = tmp_path / "newstages"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "mine.py").write_text(STAGE)
    (package / "helper.py").write_text("raise ImportError('a helper is never imported by discovery')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    specs = discover("newstages", [str(package)])
    assert list(specs) == ["mine"] and "newstages.helper" not in sys.modules
    spec = specs["mine"]
    parser = argparse.ArgumentParser()
    add_options(parser, specs.values())
    args = parser.parse_args(["--mine-model", "large", "--mine-fast"])
    config = spec.config_from(args)
    assert (config.model_type, config.fast) == ("large", True)
    assert spec.config_from(parser.parse_args([])) == spec.config()
    assert spec.build(config=config) == ("built", config) and spec.needs_depth
    assert describe_config(config) == {"model_type": "large", "fast": True}
    with pytest.raises(SystemExit):
        parser.parse_args(["--mine-model", "huge"])


def test_two_stages_of_one_name_or_one_flag_for_two_fields_are_refused(tmp_path, monkeypatch):
    package = tmp_path / "twice"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text(STAGE)
    (package / "b.py").write_text(STAGE)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(CnosError, match="two stages are named 'mine'"):
        discover("twice", [str(package)])

    @dataclass(frozen=True)
    class Config:
        a: str = "x"
        b: str = "y"

    specs = [StageSpec("one", build=dict, config=Config, options=(Option("--flag", "a"),)),
             StageSpec("two", build=dict, config=Config, options=(Option("--flag", "b"),))]
    with pytest.raises(CnosError, match="--flag: two stages give it to different fields"):
        add_options(argparse.ArgumentParser(), specs)


def test_the_registries_and_the_weights_table_come_from_the_specs():
    assert {"sam", "sam2", "fastsam", "classical", "rgbd", "rgbd+classical", "gt"} <= set(PROPOSERS)
    assert {"cnos", "sam6d"} <= set(SCORERS) and SCORERS["sam6d"].uses_depth and not SCORERS["cnos"].uses_depth
    assert PROPOSERS["rgbd"].needs_depth and PROPOSERS["rgbd+classical"].needs_depth
    assert not any(PROPOSERS[name].needs_depth for name in ("sam", "sam2", "fastsam", "classical", "gt"))
    declared = [name for registry in (PROPOSERS, DESCRIPTORS) for spec in registry.values()
                for name in spec.checkpoints]
    assert sorted(declared) == sorted(CHECKPOINTS) and len(declared) == len(set(declared))
    assert CHECKPOINTS["sam2_hiera_l"].url.endswith("/sam2.1_hiera_large.pt")
    assert all(spec.config is not None for spec in PROPOSERS.values() if spec.options)


def test_a_numeric_option_is_parsed_as_its_fields_type():
    from cnos_runtime.config import ClassicalConfig

    parser = argparse.ArgumentParser()
    add_options(parser, PROPOSERS.values())
    assert PROPOSERS["classical"].config_from(parser.parse_args([])) == ClassicalConfig()
    args = parser.parse_args(["--classical-width", "320"])
    assert PROPOSERS["classical"].config_from(args) == ClassicalConfig(input_width=320)
    with pytest.raises(SystemExit):
        parser.parse_args(["--classical-width", "wide"])
    with pytest.raises(CnosError, match="input_width must be >= 16"):
        PROPOSERS["classical"].config_from(parser.parse_args(["--classical-width", "8"]))


def test_a_boolean_option_switches_its_field_on():
    from cnos_runtime.proposals.learned import LearnedConfig

    parser = argparse.ArgumentParser()
    add_options(parser, PROPOSERS.values())
    assert PROPOSERS["learned"].config_from(parser.parse_args([])) == LearnedConfig()
    on = PROPOSERS["learned"].config_from(parser.parse_args(["--learned-objectness"]))
    assert on == LearnedConfig(objectness=True) and not LearnedConfig().objectness
