"""Fuzzing the g2o parser: whatever the text, it returns a graph or raises G2oParseError."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from graph_slam_backend.io.g2o import G2oParseError, parse_g2o

TAGS = ["VERTEX_SE2", "EDGE_SE2", "VERTEX_SE3:QUAT", "EDGE_SE3:QUAT", "FIX", "#", "UNKNOWN_TAG"]
NUMBER = st.one_of(
    st.integers(-3, 5).map(str),
    st.floats(allow_nan=True, allow_infinity=True, width=64).map(repr),
    st.sampled_from(["nan", "inf", "-0", "1e400", "0x10", "1,5", "", "1.0.0", "\u0661"]),
    st.text(alphabet="0123456789.-+eE abc\t", max_size=6),
)
LINE = st.builds(lambda tag, fields: " ".join([tag, *fields]), st.sampled_from(TAGS),
                 st.lists(NUMBER, max_size=32))
TEXT = st.one_of(
    st.lists(LINE, max_size=12).map("\n".join),
    st.text(max_size=300),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(TEXT)
def test_parser_raises_only_its_documented_error(text):
    try:
        graph, report = parse_g2o(text)
    except G2oParseError as exc:
        assert str(exc)
        return
    assert graph.num_poses >= 1
    assert np.all(np.isfinite(graph.poses))
    assert np.all(np.isfinite(graph.information))


@settings(max_examples=200, deadline=None)
@given(st.lists(LINE, min_size=1, max_size=8), st.integers(0, 3))
def test_valid_file_with_garbage_lines_names_the_bad_line(garbage, where):
    lines = ["VERTEX_SE2 0 0 0 0", "VERTEX_SE2 1 1 0 0", "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1"]
    bad = lines[:where] + garbage + lines[where:]
    try:
        parse_g2o("\n".join(bad))
    except G2oParseError as exc:
        assert 0 <= exc.line_number <= len(bad)
