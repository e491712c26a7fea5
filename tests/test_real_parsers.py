"""The annotation parsers of the real datasets: OpenCV YAML, InOutDoor objects, RGB-D People
track lines; hand-written cases and property-based (hypothesis) round trips."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adafuse.data.real.inoutdoor import parse_inoutdoor_annotation
from adafuse.data.real.opencv_yaml import parse_opencv_yaml
from adafuse.data.real.problems import BadInputError
from adafuse.data.real.rgbd_people import FIELDS, parse_track_line

OPENCV_DOC = """%YAML:1.0
annotation:
   folder: "InOutDoorPeople"
   object:
      -
         name: person
         bndbox:
            xmin: 832
            ymin: 389.
            xmax: 1040
            ymax: 903
calib: !!opencv-matrix
   rows: 1
   cols: 2
   dt: d
   data: [ 1., 2.5 ]
"""


def test_opencv_yaml_directive_tags_and_line_numbers():
    doc = parse_opencv_yaml(OPENCV_DOC, "a.yml")
    obj = doc["annotation"]["object"][0]
    assert obj["bndbox"] == {"xmin": 832, "ymin": 389.0, "xmax": 1040, "ymax": 903}
    assert doc["annotation"]["folder"] == "InOutDoorPeople"
    assert doc["calib"]["data"] == [1.0, 2.5]  # the opencv-matrix tag does not stop reading
    # Line numbers are those of the file (the blanked directive line still counts).
    assert doc.line_of("annotation") == 2
    assert obj["bndbox"].line_of("ymax") == 11
    assert doc["annotation"]["object"].item_lines == [6]


@pytest.mark.parametrize("text,message", [
    ("%YAML:1.0\na: [1, 2\nb: 3\n", "x.yml:3: not valid YAML"),
    ("%YAML:1.0\n", "x.yml: empty YAML document"),
    ("%YAML:1.0\na: 1\na: 2\n", "x.yml:3: duplicate key 'a' (first on line 2)"),
])
def test_opencv_yaml_errors_name_file_and_line(text, message):
    with pytest.raises(BadInputError, match="^" + re.escape(message)):
        parse_opencv_yaml(text, "x.yml")


def _write(tmp_path, text, name="f.yml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_annotation_without_object_is_a_frame_without_people(tmp_path):
    path = _write(tmp_path, "%YAML:1.0\nannotation:\n   folder: x\n   filename: a.png\n")
    assert parse_inoutdoor_annotation(path) == ([], 0)


def test_annotation_single_object_mapping_other_class_and_difficult(tmp_path):
    text = ("%YAML:1.0\nannotation:\n   object:\n      name: person\n      difficult: 1\n"
            "      bndbox:\n         xmin: 1\n         ymin: 2\n         xmax: 30\n"
            "         ymax: 40\n")
    boxes, others = parse_inoutdoor_annotation(_write(tmp_path, text))
    assert others == 0 and len(boxes) == 1
    assert boxes[0].box == (1.0, 2.0, 30.0, 40.0) and boxes[0].difficult
    text2 = text.replace("name: person", "name: dog")
    assert parse_inoutdoor_annotation(_write(tmp_path, text2, "g.yml")) == ([], 1)


@pytest.mark.parametrize("edit,message", [
    (("            ymax: 903\n", ""), r"f.yml:8: object 1: bndbox has no 'ymax'"),
    (("         bndbox:\n", "         box:\n"), r"f.yml:6: object 1 has no 'bndbox'"),
    (("xmax: 1040", "xmax: 500"), r"f.yml:8: object 1: box has negative size \(width -332"),
    (("xmax: 1040", "xmax: 832"), r"f.yml:8: object 1: box has zero size"),
    (("xmax: 1040", "xmax: abc"), r"f.yml:10: object 1.bndbox.xmax is not a number: 'abc'"),
    (("annotation:", "annotations:"), r"f.yml:2: no 'annotation' mapping"),
])
def test_annotation_errors_name_file_and_line(tmp_path, edit, message):
    text = OPENCV_DOC.split("calib:")[0].replace(*edit)
    with pytest.raises(BadInputError, match=message):
        parse_inoutdoor_annotation(_write(tmp_path, text))


coords = st.integers(min_value=0, max_value=1900)


@st.composite
def voc_boxes(draw):
    x1, y1 = draw(coords), draw(coords)
    return (x1, y1, x1 + draw(st.integers(1, 400)), y1 + draw(st.integers(1, 400)),
            draw(st.booleans()))


@settings(max_examples=60, deadline=None)
@given(st.lists(voc_boxes(), max_size=5), st.booleans(), st.sampled_from(["", ".", ".0"]))
def test_property_annotation_round_trip(tmp_path_factory, boxes, floats, suffix):
    """Whatever boxes an OpenCV writer puts in the file (ints or OpenCV's "832." floats),
    the parser gives them back, in order, with their flags and lines."""
    lines = ["%YAML:1.0", "annotation:", "   filename: x.png"]
    if boxes:
        lines.append("   object:")
    for x1, y1, x2, y2, difficult in boxes:
        s = suffix if floats else ""
        lines += ["      -", "         name: person", f"         difficult: {int(difficult)}",
                  "         bndbox:", f"            xmin: {x1}{s}", f"            ymin: {y1}{s}",
                  f"            xmax: {x2}{s}", f"            ymax: {y2}{s}"]
    path = tmp_path_factory.mktemp("y") / "a.yml"
    path.write_text("\n".join(lines) + "\n")
    parsed, others = parse_inoutdoor_annotation(path)
    assert others == 0
    assert [(*b.box, b.difficult) for b in parsed] == [
        (float(x1), float(y1), float(x2), float(y2), d) for x1, y1, x2, y2, d in boxes]
    assert [b.line for b in parsed] == [6 + 8 * k for k in range(len(boxes))]


def test_track_line_fields():
    tb = parse_track_line("seq0_0001_0.ppm 1294833378.409 62 30 30 12 60 30 30 12 0",
                          path="t.txt", line=3, track_id=2)
    assert tb.image == "seq0_0001_0" and tb.timestamp == pytest.approx(1294833378.409)
    assert tb.depth_box == (62, 30, 30, 12) and tb.rgb_box == (60, 30, 30, 12)
    assert not tb.visible and tb.track_id == 2 and tb.line == 3
    assert parse_track_line("# a comment") is None and parse_track_line("   ") is None
    # Commas as separators are read too.
    assert parse_track_line("a_1_0, 1, 1,2,3,4, 5,6,7,8, 1").rgb_box == (5, 6, 7, 8)


@pytest.mark.parametrize("line,message", [
    ("seq0_0001_0 1.0 1 2 3 4 5 6 7", r"t.txt:7: expected 11 fields .*got 9"),
    ("seq0_0001_0 1.0 1 2 3 4 5 6 7 8 1 9", r"t.txt:7: expected 11 fields .*got 12"),
    ("seq0_0001_0 1.0 1 2 -3 4 5 6 7 8 1", r"t.txt:7: depth box has negative size \(w -3"),
    ("seq0_0001_0 1.0 1 2 3 4 5 6 7 -8 1", r"t.txt:7: RGB box has negative size"),
    ("seq0_0001_0 1.0 1 2 3 4 5 6 0 8 1", r"t.txt:7: RGB box has zero size"),
    ("seq0_0001_0 1.0 1 2 3 x 5 6 7 8 1", r"t.txt:7: depth h is not a number: 'x'"),
    ("seq0_0001_0 1.0 1 2 3 4 5 6 7 8 2", r"t.txt:7: visibility must be 0 or 1"),
    ("seq0_0001_0 nan 1 2 3 4 5 6 7 8 1", r"t.txt:7: timestamp is not finite"),
])
def test_track_line_errors_name_file_and_line(line, message):
    with pytest.raises(BadInputError, match=message):
        parse_track_line(line, path="t.txt", line=7)


box_values = st.integers(-50, 700)
sizes = st.integers(1, 300)


@settings(max_examples=100, deadline=None)
@given(st.tuples(box_values, box_values, sizes, sizes), st.tuples(box_values, box_values, sizes,
       sizes), st.booleans(), st.floats(0, 2e9, allow_nan=False), st.sampled_from([" ", "\t",
                                                                                  ", "]))
def test_property_track_line_round_trip(depth_box, rgb_box, visible, timestamp, sep):
    text = sep.join(["seq0_0042_1", repr(timestamp), *map(str, depth_box), *map(str, rgb_box),
                     str(int(visible))])
    tb = parse_track_line(text, path="t.txt", line=1)
    assert tb.image == "seq0_0042_1" and tb.timestamp == timestamp
    assert tb.depth_box == depth_box and tb.rgb_box == rgb_box and tb.visible == visible


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 99).map(str), max_size=14).filter(
    lambda t: len(t) != len(FIELDS) - 1))
def test_property_track_line_with_wrong_field_count_is_an_error(numbers):
    with pytest.raises(BadInputError, match=r"^t.txt:5: expected 11 fields"):
        parse_track_line(" ".join(["seq0_0001_0", *numbers]), path="t.txt", line=5)


@settings(max_examples=60, deadline=None)
@given(st.integers(-300, -1), st.integers(0, 9), st.booleans())
def test_property_negative_box_is_an_error(negative, index, width):
    values = [5, 5, 10, 10, 5, 5, 10, 10]
    values[(index % 2) * 4 + (2 if width else 3)] = negative
    text = "seq0_0001_0 1.0 " + " ".join(map(str, values)) + " 1"
    with pytest.raises(BadInputError, match="negative size"):
        parse_track_line(text, path="t.txt", line=1)
