"""nvos.config: a dataclass's fields as command-line flags."""

import argparse

import pytest

from nvos.config import add_options, from_args
from nvos.select import SelectConfig


def test_only_adds_the_named_fields_with_their_defaults_and_help():
    parser = argparse.ArgumentParser()
    add_options(parser, SelectConfig, only=("refine_views", "position_reach"))
    flags = {a.dest: a for a in parser._actions if a.dest != "help"}
    assert set(flags) == {"refine_views", "position_reach"}
    assert flags["position_reach"].default == SelectConfig().position_reach
    assert "v_XYZ" in flags["position_reach"].help
    config = from_args(SelectConfig, parser.parse_args(["--refine-views", "0", "--position-reach", "0.5"]))
    assert (config.refine_views, config.position_reach, config.lift) == (0, 0.5, SelectConfig().lift)


def test_an_unknown_field_is_a_clear_error():
    with pytest.raises(ValueError, match="SelectConfig has no field refine_view"):
        add_options(argparse.ArgumentParser(), SelectConfig, only=("refine_view",))
