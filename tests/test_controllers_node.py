"""lapd-controllers-node's arguments: which nodes it composes (the composed graph itself:
tests/test_graph_composed.py)."""
import pytest

from lapd_model.validation import ConfigError
from lapd_sim.controllers_node import FACTORIES, parse_nodes


def test_the_nodes_in_the_order_given():
    assert parse_nodes(["--nodes", "nmpc,ancillary,supervisor"]) == ["nmpc", "ancillary", "supervisor"]
    assert parse_nodes(["--nodes", "ancillary, supervisor"]) == ["ancillary", "supervisor"]


@pytest.mark.parametrize("argv, message", [
    ([], "usage: lapd-controllers-node --nodes"),
    (["--nodes"], "usage: lapd-controllers-node --nodes"),
    (["--nodes", "nmpc", "extra"], "usage: lapd-controllers-node --nodes"),
    (["--nodes", ","], "--nodes: name the nodes to compose"),
    (["--nodes", "nmpc,plant"], "--nodes: 'plant' must be one of nmpc, ancillary, supervisor"),
    (["--nodes", "nmpc,nmpc"], "--nodes: a node given twice"),
])
def test_bad_arguments_are_refused_naming_them(argv, message):
    with pytest.raises(ConfigError, match=message):
        parse_nodes(argv)


def test_it_holds_the_three_controller_nodes():
    assert set(FACTORIES) == {"nmpc", "ancillary", "supervisor"}
