"""Key expressions: plant ids are one literal chunk, patterns select plants and nothing else."""

from __future__ import annotations

import pytest
import zenoh

from etpo.shared.errors import InputError
from etpo.shared.keys import PlantKeys, plant_id_from_key, validate_plant_id


@pytest.mark.parametrize("pid", ["academic", "three_tank", "tank-1", "A.b_c-9", "x" * 64, "7"])
def test_valid_plant_ids(pid: str) -> None:
    keys = PlantKeys.for_plant(pid)
    assert keys.samples == f"etpo/{pid}/y"
    assert keys.status == f"etpo/{pid}/sensor/status"
    assert keys.alive == f"etpo/{pid}/sensor/alive"
    assert keys.estimate == f"etpo/{pid}/estimate"
    for key in (keys.samples, keys.status, keys.alive, keys.estimate):
        zenoh.KeyExpr(key)  # every key is a valid, canonical Zenoh key expression
        assert plant_id_from_key(key) == pid
    assert not keys.is_pattern


@pytest.mark.parametrize("pid", ["", "a/b", "*", "**", "tank-$*", "a?b", "a#b", "-lead", "x" * 65, "sp ace", "é"])
def test_invalid_plant_ids_name_the_problem(pid: str) -> None:
    with pytest.raises(InputError, match=r"invalid plant id .*letters, digits"):
        validate_plant_id(pid)


@pytest.mark.parametrize(
    ("pattern", "matches", "not_matches"),
    [
        ("etpo/*/y", ["etpo/a/y", "etpo/tank-7/y"], ["etpo/a/estimate", "etpo/a/sensor/status", "etpo/a/b/y"]),
        ("etpo/line1-$*/y", ["etpo/line1-3/y", "etpo/line1-/y"], ["etpo/line2-3/y", "etpo/line1-3/estimate"]),
        ("etpo/tank/y", ["etpo/tank/y"], ["etpo/tank2/y"]),
    ],
)
def test_patterns_select_sample_keys_of_plants(pattern: str, matches: list[str], not_matches: list[str]) -> None:
    keys = PlantKeys.for_pattern(pattern)
    ke = zenoh.KeyExpr(keys.samples)
    assert keys.samples == pattern
    for k in matches:
        assert ke.intersects(k), k
    for k in not_matches:
        assert not ke.intersects(k), k
    # The derived status/liveliness patterns select the same plants.
    assert zenoh.KeyExpr(keys.alive).intersects(matches[0].replace("/y", "/sensor/alive"))
    assert not zenoh.KeyExpr(keys.alive).intersects(not_matches[0])


@pytest.mark.parametrize(
    "pattern", ["etpo/**/y", "etpo/*", "etpo/a/b/y", "other/*/y", "etpo/*/estimate", "etpo/a?/y", "etpo//y", "*"]
)
def test_invalid_patterns_say_what_is_expected(pattern: str) -> None:
    with pytest.raises(InputError, match="invalid plant pattern"):
        PlantKeys.for_pattern(pattern)


@pytest.mark.parametrize("key", ["etpo", "etpo/a", "other/a/y", "etpo/a$b/y", "etpo//y"])
def test_plant_id_from_foreign_keys_is_none(key: str) -> None:
    assert plant_id_from_key(key) is None
