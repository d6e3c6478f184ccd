"""The scenario TOML writer: what it writes, tomllib reads back as the same data."""

from __future__ import annotations

import math
import tomllib
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from formation.scenario.toml_out import dumps_toml

_SCALARS = (st.booleans() | st.integers(min_value=-(2**63), max_value=2**63 - 1)
            | st.floats(allow_nan=False) | st.text())
_VALUES = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4), max_leaves=8)
_TABLES = st.recursive(
    st.dictionaries(st.text(min_size=1), _VALUES, max_size=4),
    lambda inner: st.dictionaries(st.text(min_size=1), inner | st.lists(inner, min_size=1,
                                                                         max_size=3), max_size=3),
    max_leaves=6)


@settings(max_examples=300, deadline=None)
@given(data=_TABLES)
def test_any_table_of_text_numbers_and_lists_reads_back_equal(data: dict[str, Any]) -> None:
    assert tomllib.loads(dumps_toml(data)) == data


def test_characters_toml_forbids_in_strings_are_escaped() -> None:
    text = "\x00\x07\x1f\x7f\"\\\t\n\r\b\fé𝄞"
    written = dumps_toml({text: text})
    assert "\x7f" not in written and "\x00" not in written
    assert tomllib.loads(written) == {text: text}


def test_infinities_and_nan_are_toml_words() -> None:
    back = tomllib.loads(dumps_toml({"a": math.inf, "b": -math.inf, "c": math.nan}))
    assert back["a"] == math.inf and back["b"] == -math.inf and math.isnan(back["c"])


def test_a_key_that_ends_in_a_newline_is_quoted() -> None:
    data = {"0\n": [], "a\n": {"b\n": 1}}
    assert tomllib.loads(dumps_toml(data)) == data
