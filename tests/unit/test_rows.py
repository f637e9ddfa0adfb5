"""The row schemas (shipbase/rows.py): one declaration per row kind, read by
the loops, the recorder, inspect and the bridge."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.process import A_COLUMNS
from plant_emulator.emulator import H_COLUMNS
from shipbase.rows import AUTOPILOT_ROW, EMULATOR_ROW, OFFLINE_ROW, Field, RowSchema
from shiphil.offline import COLUMNS

SCHEMAS = (AUTOPILOT_ROW, EMULATOR_ROW, OFFLINE_ROW)


def test_the_loops_use_the_schemas():
    assert A_COLUMNS == AUTOPILOT_ROW.names
    assert H_COLUMNS == EMULATOR_ROW.names
    assert COLUMNS == OFFLINE_ROW.names


@pytest.mark.parametrize("schema", SCHEMAS, ids=lambda s: s.kind)
def test_every_field_has_a_unit_and_entities_are_distinct(schema):
    assert all(f.unit for f in schema.fields)
    ents = [f.entity for f in schema.fields if f.entity is not None]
    assert len(ents) == len(set(ents))
    assert all(e.startswith("/") for e in ents)


def test_can_fields_are_recorded_only_with_can():
    plain, can = AUTOPILOT_ROW.entity_map(), AUTOPILOT_ROW.entity_map(can=True)
    assert "fb_rudder" in can and "fb_rudder" not in plain
    assert set(can) - set(plain) == {f.name for f in AUTOPILOT_ROW.fields if f.can}
    assert "stamp_us" not in can  # kept in the history, not recorded


def test_state_entities_say_whose_state_it_is():
    assert AUTOPILOT_ROW.entity_map()["x"] == "/estimate/x"  # what the autopilot believes
    assert EMULATOR_ROW.entity_map()["x"] == "/truth/x"
    assert OFFLINE_ROW.entity_map()["est_x"] == "/estimate/x" and OFFLINE_ROW.entity_map()["x"] == "/truth/x"


def test_arrays_by_name_and_units():
    s = RowSchema("t", [Field("a", "m"), Field("b", "s")])
    out = s.arrays([(1.0, 2.0), (3.0, 4.0)])
    np.testing.assert_array_equal(out["a"], [1.0, 3.0])
    assert s.unit("b") == "s" and s.index["b"] == 1 and len(s) == 2
    assert s.arrays([])["a"].shape == (0,)
    with pytest.raises(ValueError, match="duplicate"):
        RowSchema("bad", [Field("a", "m"), Field("a", "s")])
