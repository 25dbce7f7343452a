"""zole.prototxt: protobuf text format as Caffe writes it."""
import math

import pytest

from zole.prototxt import Enum, load, parse, repeated


def test_caffe_layer_with_repeated_and_nested_fields():
    text = """
    # a comment line
    name: "DispNetC"   # trailing comment
    layer {
      name: "conv1"
      type: "Convolution"
      bottom: "img0"
      bottom: "img1"
      param { lr_mult: 1 decay_mult: 1 }
      param: { lr_mult: 1, decay_mult: 0 }
      convolution_param < num_output: 64 kernel_size: 7 >
    }
    layer { name: "relu"; type: "ReLU" }
    """
    net = parse(text)
    assert net["name"] == "DispNetC"
    layers = repeated(net, "layer")
    assert [layer["name"] for layer in layers] == ["conv1", "relu"]
    conv1 = layers[0]
    assert conv1["bottom"] == ["img0", "img1"]
    assert conv1["param"] == [{"lr_mult": 1, "decay_mult": 1}, {"lr_mult": 1, "decay_mult": 0}]
    assert conv1["convolution_param"] == {"num_output": 64, "kernel_size": 7}
    assert repeated(layers[1], "bottom") == []
    assert repeated(conv1, "name") == ["conv1"]


@pytest.mark.parametrize("literal, expected", [
    ("1", 1), ("-3", -3), ("0x1F", 31), ("010", 8), ("0", 0),
    ("0.00392156862745098", 0.00392156862745098), ("1e-4", 1e-4), ("5e-05", 5e-05),
    ("-0.5", -0.5), (".25", 0.25), ("2.", 2.0), ("1.5f", 1.5),
])
def test_numbers(literal, expected):
    value = parse(f"x: {literal}")["x"]
    assert value == expected and type(value) is type(expected)


def test_special_floats_bools_enums_and_strings():
    message = parse('a: inf b: -inf c: nan t: true f: false T: True e: LINEAR '
                    's: "x\\"y\\n\\t\\101\\x42" u: \'single\' v: "con" "cat"')
    assert message["a"] == math.inf and message["b"] == -math.inf and math.isnan(message["c"])
    assert message["t"] is True and message["f"] is False and message["T"] is True
    assert message["e"] == "LINEAR" and isinstance(message["e"], Enum)
    assert not isinstance(parse('e: "LINEAR"')["e"], Enum)
    assert message["s"] == 'x"y\n\tAB'
    assert message["u"] == "single" and message["v"] == "concat"


def test_list_syntax_stays_a_list():
    message = parse("dim: [1, 3, 64] one: [7] empty: [] msgs: [{a: 1}, {a: 2}]")
    assert message["dim"] == [1, 3, 64]
    assert message["one"] == [7]
    assert message["empty"] == []
    assert message["msgs"] == [{"a": 1}, {"a": 2}]


def test_empty_text_and_empty_message():
    assert parse("") == {}
    assert parse("  # only a comment\n") == {}
    assert parse("layer {}") == {"layer": {}}


@pytest.mark.parametrize("text, fragment", [
    ('layer {\n  name: "x"\n', "missing '}'"),
    ("layer {\n  name \"x\"\n}", "line 2, column 8"),
    ("a: 1 }", "line 1, column 6"),
    ("a: }", "expected a value"),
    ("a: 1 @", "unexpected character '@'"),
    ('a: "unterminated', "unexpected character"),
    ("a: -LINEAR", "bad value"),
    ("a: [1 2]", "',' or ']'"),
])
def test_errors_name_line_and_column(text, fragment):
    with pytest.raises(ValueError, match="prototxt") as info:
        parse(text)
    assert fragment in str(info.value)


def test_load_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.prototxt"):
        load(tmp_path / "missing.prototxt")
    bad = tmp_path / "bad.prototxt"
    bad.write_text("layer {\n name: 1 2\n")
    with pytest.raises(ValueError, match="bad.prototxt.*line 2"):
        load(bad)
    good = tmp_path / "good.prototxt"
    good.write_text('net: "x.prototxt"\nmax_iter: 10\n')
    assert load(good) == {"net": "x.prototxt", "max_iter": 10}


def test_parse_refuses_bytes():
    with pytest.raises(TypeError):
        parse(b"a: 1")
