import pytest

from bridge.errors import ConfigError
from bridge.faults import LinkSpec, parse_links, spec_for


def test_defaults_are_a_perfect_link():
    spec = LinkSpec()
    assert spec.is_clean and not spec.has_timing and spec.to_mapping() == {}


def test_scenario_form_with_direction_overrides():
    table = {
        "air": {"delay": 0.5, "jitter": 0.1, "loss": 0.01, "noise": {"x": 1.0},
                "down": {"loss": 0.05, "noise": {"perception_t": 0.2}}},
        "sensing": {"up": {"noise": {"wind_u": 0.5}}},
    }
    links = parse_links(table)
    up, down = links["air"]["up"], links["air"]["down"]
    assert up.loss == 0.01 and down.loss == 0.05 and up.delay == down.delay == 0.5
    assert up.delay_dist == "uniform"
    assert down.noise_map == {"x": 1.0, "perception_t": 0.2}
    assert links["sensing"]["up"].noise_map == {"wind_u": 0.5} and links["sensing"]["down"].is_clean
    assert spec_for(links, "backhaul", "up") == LinkSpec()


@pytest.mark.parametrize("table, text", [
    ({"air": {"up": {"los": 0.1}}}, r"unknown key links\.air\.up\.los \(did you mean 'loss'\?\)"),
    ({"air": {"dleay": 0.1}}, r"links\.air\.dleay \(did you mean 'delay'\?\)"),
    ({"ari": {}}, r"unknown link links\.ari \(did you mean 'air'\?\)"),
    ({"air": {"loss": 1.5}}, r"links\.air\.loss: must be a probability"),
    ({"air": {"down": {"loss": -0.1}}}, r"links\.air\.down\.loss"),
    ({"air": {"delay": "1s"}}, r"links\.air\.delay: expected a number"),
    ({"air": {"partition": 1}}, r"links\.air\.partition: expected true or false"),
    ({"air": {"queue_limit": 1.5}}, r"links\.air\.queue_limit: expected an integer"),
    ({"air": {"delay": -1.0}}, r"links\.air\.delay: must be >= 0"),
    ({"air": {"delay_dist": "paretto"}}, r"links\.air\.delay_dist.*did you mean 'pareto'"),
    ({"air": {"jitter": 0.1, "delay_dist": "constant"}}, r"links\.air\.jitter"),
    ({"air": {"noise": {"wind_x": 1.0}}}, r"links\.air\.noise\.wind_x \(did you mean"),
    ({"air": {"noise": 3}}, r"links\.air\.noise: expected a table"),
    ({"air": 3}, r"links\.air: expected a table"),
    ({"air": {"up": 3}}, r"links\.air\.up: expected a table"),
    ({"air": {"ge_p": 0.1, "ge_r": 0.0}}, r"links\.air\.ge_r"),
])
def test_bad_tables_name_the_key_path(table, text):
    with pytest.raises(ConfigError, match=text):
        parse_links(table)


def test_from_mapping_roundtrip_and_hash():
    spec = LinkSpec.from_mapping({"delay": 1.0, "jitter": 0.2, "delay_dist": "normal", "noise": {"x": 0.1},
                                  "reorder": True}, "links.air")
    assert LinkSpec.from_mapping(spec.to_mapping()) == spec
    assert spec.spec_hash() == LinkSpec.from_mapping(spec.to_mapping()).spec_hash()
    assert spec.spec_hash() != LinkSpec().spec_hash()
    with pytest.raises(ConfigError, match="links.x.bogus"):
        LinkSpec.from_mapping({"bogus": 1}, "links.x")
