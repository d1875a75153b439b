"""The strict loader of configs and records (``running.strict.from_dict``): optional fields, enums,
unions, nested records and lists of them, numbers kept as written; every refusal one line naming
the field's path (no training, no JAX)."""

from __future__ import annotations

import dataclasses
import enum
import json

import pytest

from pbomac.errors import ConfigError
from pbomac.running.config import TrainConfig, config_from_json, to_dict
from pbomac.running.strict import Number, coerce, from_dict


class Colour(enum.Enum):
    RED = "red"
    GREEN = "green"


class Level(enum.IntEnum):
    LOW = 1
    HIGH = 2


@dataclasses.dataclass(frozen=True)
class Leaf:
    name: str
    weight: float = 1.0
    count: Number | None = None


@dataclasses.dataclass(frozen=True)
class Tree:
    leaves: tuple[Leaf, ...] = ()
    extra: list[Leaf] = dataclasses.field(default_factory=list)
    best: Leaf | None = None
    colour: Colour = Colour.RED
    level: Level | None = None
    note: str | None = None
    source: dict | str | None = None
    pair: tuple[int, str] = (0, "")
    tags: tuple = ()


def test_optional_enum_union_and_nested_records_load():
    data = {
        "leaves": [{"name": "a"}, {"name": "b", "weight": 2, "count": 3}],
        "extra": [{"name": "c", "count": 2.5}],
        "best": {"name": "d"},
        "colour": "green",
        "level": 2,
        "note": None,
        "source": "preset",
        "pair": [1, "x"],
        "tags": [1, "two", None],
    }
    tree = from_dict(Tree, data)
    assert tree.leaves == (Leaf("a"), Leaf("b", 2.0, 3)) and tree.extra == [Leaf("c", 1.0, 2.5)]
    assert tree.best == Leaf("d") and tree.colour is Colour.GREEN and tree.level is Level.HIGH
    assert (tree.note, tree.source, tree.pair, tree.tags) == (None, "preset", (1, "x"), (1, "two", None))
    assert from_dict(Tree, {"source": {"env": "x"}, "best": None, "level": None}).source == {"env": "x"}
    assert from_dict(Tree, {"colour": Colour.GREEN}).colour is Colour.GREEN  # a member is its own value


def test_a_number_is_kept_as_written_and_a_float_field_normalised():
    leaf = from_dict(Leaf, {"name": "a", "weight": 3, "count": 3})
    assert type(leaf.weight) is float and type(leaf.count) is int  # float: 3.0; Number: 3 as written
    assert json.dumps(dataclasses.asdict(leaf)) == '{"name": "a", "weight": 3.0, "count": 3}'
    assert coerce(Number | None, 0.25, "x") == 0.25 and coerce(Number | None, None, "x") is None
    cfg = config_from_json({"pbomac": {"lambda_ratio": 8}})  # configs as before: 8 is written 8.0
    assert to_dict(cfg)["pbomac"]["lambda_ratio"] == 8.0 and config_from_json(to_dict(cfg)) == cfg


@pytest.mark.parametrize(
    "data, message",
    [
        ({"note": 3}, "config field note: expected str or null, got 3"),
        ({"level": 3}, "config field level: unknown level 3; known: 1, 2"),
        ({"level": True}, "config field level: unknown level True; known: 1, 2"),  # true is not 1
        ({"colour": "blue"}, "config field colour: unknown colour 'blue'; known: red, green"),
        ({"colour": None}, "config field colour: unknown colour None; known: red, green"),
        ({"source": 3}, "config field source: expected dict or str or null, got 3"),
        ({"best": "d"}, "config field best: expected Leaf or null, got 'd'"),
        ({"best": {"name": 1}}, "config field best.name: expected a string, got 1"),
        ({"best": {}}, "missing config field(s) best.name"),
        ({"leaves": {"name": "a"}}, "config field leaves: expected a list, got {'name': 'a'}"),
        ({"leaves": [{"name": "a"}, 5]}, "config field leaves[1]: expected an object, got 5"),
        ({"leaves": [{"name": "a"}, {"name": "b", "colour": 1}]}, "unknown config field(s) leaves[1].colour"),
        ({"leaves": [{"name": "a", "count": "3"}]}, "config field leaves[0].count: expected float or null, got '3'"),
        ({"extra": [{"name": "c", "weight": True}]}, "config field extra[0].weight: expected a number, got True"),
        ({"pair": [1, 2]}, "config field pair[1]: expected a string, got 2"),
        ({"pair": [1]}, "config field pair: expected a list of 2, got [1]"),
        ({"tags": "abc"}, "config field tags: expected a list, got 'abc'"),
        ({"note": "bad\nline", "colour": "a\nb"}, "config field colour: unknown colour 'a\\nb'"),
    ],
)
def test_a_wrong_type_is_a_one_line_error_naming_its_path(data, message):
    with pytest.raises(ConfigError) as info:
        from_dict(Tree, data)
    assert message in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_config_lists_name_the_element():
    with pytest.raises(ConfigError, match=r"config field td3bc\.hidden\[1\]: expected an integer, got 'x'"):
        config_from_json({"td3bc": {"hidden": [8, "x"]}})
    with pytest.raises(ConfigError, match=r"config field certificate\.choices\[0\]: expected an object, got 3"):
        config_from_json({"certificate": {"choices": [3]}})
    assert from_dict(TrainConfig, {"td3bc": {"hidden": [8.0, 8]}}).td3bc.hidden == (8, 8)


def test_an_unsupported_type_is_refused_by_name():
    @dataclasses.dataclass
    class Odd:
        when: set = dataclasses.field(default_factory=set)

    with pytest.raises(ConfigError, match="config field when: unsupported type"):
        from_dict(Odd, {"when": [1]})
