"""Fuzzing the g2o parser: whatever the text, it returns a graph or raises G2oParseError.

Besides free-form text, lines are built the way a real file is (a tag, vertex ids, the
tag's exact number count), with ids across and beyond the int64 range and files that hold
edges but no vertices, so the checks after tokenizing (id range, unknown vertices, the
graph build) are reached too.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from graph_slam_backend.io.g2o import G2oParseError, parse_g2o
from graph_slam_backend.tools.optimize import main as optimize_main

TAGS = ["VERTEX_SE2", "EDGE_SE2", "VERTEX_SE3:QUAT", "EDGE_SE3:QUAT", "FIX", "#", "UNKNOWN_TAG"]
NUMBER = st.one_of(
    st.integers(-3, 5).map(str),
    st.floats(allow_nan=True, allow_infinity=True, width=64).map(repr),
    st.sampled_from(["nan", "inf", "-0", "1e400", "0x10", "1,5", "", "1.0.0", "\u0661"]),
    st.text(alphabet="0123456789.-+eE abc\t", max_size=6),
)
INT64_MAX = 2**63 - 1
#: Vertex ids: small ones (so edges find their vertices), the int64 edges and beyond.
VERTEX_ID = st.one_of(
    st.integers(0, 4),
    st.sampled_from([INT64_MAX, INT64_MAX + 1, 2**64, 2**64 + 1, -(2**63), -(2**63) - 1, 10**30]),
    st.integers(-(2**70), 2**70),
).map(str)
#: Well-formed numbers, mostly: the value checks run rather than the tokenizer's.
VALUE = st.one_of(st.floats(-10, 10, allow_nan=False).map(repr), st.sampled_from(["1", "0"]),
                  NUMBER)
FIELDS = {"VERTEX_SE2": (1, 3), "EDGE_SE2": (2, 9), "VERTEX_SE3:QUAT": (1, 7),
          "EDGE_SE3:QUAT": (2, 28), "FIX": (3, 0)}


def _structured_line(tag: str, ids: list[str], values: list[str]) -> str:
    count_ids, count_values = FIELDS[tag]
    return " ".join([tag, *ids[:count_ids], *values[:count_values]])


STRUCTURED_LINE = st.builds(
    _structured_line, st.sampled_from(sorted(FIELDS)),
    st.lists(VERTEX_ID, min_size=3, max_size=3), st.lists(VALUE, min_size=28, max_size=28),
)
LINE = st.builds(lambda tag, fields: " ".join([tag, *fields]), st.sampled_from(TAGS),
                 st.lists(NUMBER, max_size=32))
EDGES_ONLY = st.lists(STRUCTURED_LINE.filter(lambda line: line.startswith("EDGE")),
                      min_size=1, max_size=6).map("\n".join)
TEXT = st.one_of(
    st.lists(LINE, max_size=12).map("\n".join),
    st.lists(st.one_of(STRUCTURED_LINE, LINE), max_size=12).map("\n".join),
    EDGES_ONLY,
    st.text(max_size=300),
)


def _check_parse(text: str) -> None:
    try:
        graph, report = parse_g2o(text)
    except G2oParseError as exc:
        assert str(exc)
        return
    assert graph.num_poses >= 1
    assert np.all(np.isfinite(graph.poses))
    assert np.all(np.isfinite(graph.information))
    assert graph.vertex_ids.dtype == np.int64 and np.all(graph.vertex_ids >= 0)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(TEXT)
def test_parser_raises_only_its_documented_error(text):
    _check_parse(text)


@settings(max_examples=150, deadline=None)
@given(EDGES_ONLY)
def test_edges_without_vertices_are_a_parse_error_on_an_edge_line(text):
    with pytest.raises(G2oParseError) as info:
        parse_g2o(text)
    assert 1 <= info.value.line_number <= text.count("\n") + 1


def test_edges_without_vertices_name_the_first_edge():
    text = "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 2 1 0 0 1 0 0 1 0 1"
    with pytest.raises(G2oParseError, match="unknown vertex 0") as info:
        parse_g2o(text)
    assert info.value.line_number == 1


@pytest.mark.parametrize("vertex_id", [str(INT64_MAX + 1), str(2**64), "1" + "0" * 30])
@pytest.mark.parametrize("template", [
    "VERTEX_SE2 {id} 0 0 0",
    "VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 {id} 1 0 0 1 0 0 1 0 1",
    "VERTEX_SE2 0 0 0 0\nFIX {id}",
    "VERTEX_SE3:QUAT {id} 0 0 0 0 0 0 1",
])
def test_vertex_id_beyond_int64_is_a_parse_error(template, vertex_id):
    text = template.format(id=vertex_id)
    with pytest.raises(G2oParseError, match="larger than") as info:
        parse_g2o(text)
    assert info.value.line_number == text.count("\n") + 1


def test_largest_int64_id_is_read():
    graph, _ = parse_g2o(f"VERTEX_SE2 {INT64_MAX} 0 0 0\nVERTEX_SE2 0 1 0 0")
    assert sorted(graph.vertex_ids.tolist()) == [0, INT64_MAX]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(text=TEXT)
def test_optimize_command_exits_2_with_one_line_on_bad_input(text, tmp_path_factory, capsys):
    path = tmp_path_factory.mktemp("fuzz") / "in.g2o"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    status = optimize_main([str(path), "--max-iterations", "2", "--json"])
    err = capsys.readouterr().err
    assert status in (0, 1, 2)
    if status == 2:
        lines = [line for line in err.splitlines() if not line.startswith("WARNING")]
        assert len(lines) == 1 and lines[0].startswith("optimize: ")
