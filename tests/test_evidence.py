"""The tables' bookkeeping without a store: seed pairing (stats.pair_seeds), Evidence's methods, and the one
registry of tables. Hand-checked on tiny inputs."""

import numpy as np
import pytest

from pgsim.analysis import tables
from pgsim.analysis.evidence import Evidence, GridTask, MissingEvidence
from pgsim.analysis.report import SECTIONS
from pgsim.analysis.stats import pair_seeds

PUSH = GridTask("s", 131072, "PushCube-v1")
PULL = GridTask("s", 131072, "PullCube-v1")
OTHER_GRID = GridTask("t", 65536, "PushCube-v1")


def test_pair_seeds_aligns_values_on_the_shared_seeds():
    pairs = pair_seeds({3: 0.3, 0: 0.0, 1: 0.1}, {1: 1.1, 4: 1.4, 0: 1.0})
    assert pairs.seeds == (0, 1)
    assert pairs.a == (0.0, 0.1) and pairs.b == (1.0, 1.1)
    assert pairs.unpaired == (3, 4)
    # any sortable keys: the report pairs on (study, seed)
    assert pair_seeds({("x", 1): 5.0}, {("x", 1): 6.0, ("y", 1): 7.0}).seeds == (("x", 1),)
    empty = pair_seeds({0: 1.0}, {1: 2.0})
    assert empty.seeds == () and empty.a == () and empty.unpaired == (0, 1)


def test_pair_seeds_drops_a_task_whose_methods_share_no_seed():
    evidence = Evidence("X", "energy and pg", [PUSH, PULL], "s")
    push = {"energy": {3: 0.5, 4: 0.6}, "pg": {0: 0.1, 1: 0.2}}
    pull = {"energy": {0: 0.5, 2: 0.6}, "pg": {0: 0.1, 1: 0.2}}
    assert evidence.check(PUSH, push, ["energy", "pg"]) and evidence.check(PULL, pull, ["energy", "pg"])
    assert evidence.pair_seeds(PUSH, push, "energy", "pg") is None
    pairs = evidence.pair_seeds(PULL, pull, "energy", "pg")
    assert pairs.seeds == (0,) and pairs.a == (0.5,) and pairs.b == (0.1,) and pairs.unpaired == (1, 2)
    assert evidence.complete == [PULL]
    assert evidence.notes() == ["not shown: no seed of energy pairs with pg for PushCube-v1 (energy seeds 3-4, "
                                "pg seeds 0-1)"]


def test_pair_seeds_names_family_keys_by_label_and_subject():
    evidence = Evidence("XI", "pg and dr", [PUSH], "s")
    found = {("pg", "restitution"): {0: 0.1}, ("dr", "restitution"): {5: 0.2}}
    required = [("pg", "restitution"), ("dr", "restitution")]
    assert evidence.check(PUSH, found, required)
    assert evidence.pair_seeds(PUSH, found, *required, label=lambda key: key[0],
                               subject="PushCube-v1 / restitution") is None
    with pytest.raises(MissingEvidence, match=r"^Table XI needs pg and dr on PushCube-v1: the store has no seed of pg "
                                              r"pairs with dr for PushCube-v1 / restitution \(pg seeds 0, dr seeds "
                                              r"5\)$"):
        evidence.raise_if_empty()


def test_accept_drop_and_complete_where_shown():
    evidence = Evidence("T", "something", [PUSH, PULL, OTHER_GRID], None)
    evidence.accept(PUSH)
    evidence.note(PULL, "no rows for PullCube-v1", touch=False)
    evidence.note(OTHER_GRID, "no rows of grid t", touch=False)
    # PUSH was accepted without touching its grid: notes of an untouched grid stay hidden
    assert evidence.complete == [PUSH] and evidence.notes() == []
    evidence.accept(PULL, touch=True)
    assert evidence.complete == [PUSH, PULL]
    assert evidence.notes() == ["not shown: no rows for PullCube-v1"]  # grid t holds none of the inputs
    evidence.drop(PUSH, "PushCube-v1 fell through")
    assert evidence.complete == [PULL]
    assert evidence.notes() == ["not shown: no rows for PullCube-v1", "not shown: PushCube-v1 fell through"]
    # a table that checks each family: the task counts complete once per row, then as the rows it has
    evidence.accept(PULL)
    evidence.complete_where_shown([(PULL, ["a"]), (OTHER_GRID, ["b"])])
    assert evidence.complete == [PULL, OTHER_GRID]


def test_the_registry_is_the_one_list_of_tables():
    assert list(tables.TABLES) == list(tables.REGISTRY)
    assert list(tables.TABLE_SECTIONS) == list(tables.REGISTRY)
    assert tables.TABLES["XI"] is tables.table_xi and tables.REGISTRY["XV"].reads == "seed_effort, family_success"
    assert tables.REGISTRY["VI"].reads == "seed_effort"  # TABLE_VI_SQL reads {seed_effort}, as README says
    sections = {key for key, *_ in SECTIONS}
    for number, entry in tables.REGISTRY.items():
        assert entry.section in sections, f"Table {number}: section {entry.section!r} is not a report section"
        assert entry.build.__name__ == f"table_{number.lower()}"


def test_a_rate_on_a_rounding_boundary_prints_the_same_whatever_its_last_bit():
    from pgsim.analysis.formatting import pm, signed

    exact = 36.25  # e.g. 29 successes in 80 episodes; DuckDB's threaded AVG returns it +- 1 ulp
    noisy = [np.nextafter(exact, 0.0), exact, np.nextafter(exact, 100.0)]
    assert {pm(value, 4.75) for value in noisy} == {"36.2 ± 4.8"}
    assert {signed(value / 100) for value in noisy} == {"+36.2"}
