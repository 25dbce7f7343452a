"""A small parser of protobuf text format, the syntax of Caffe's ``.prototxt`` files.

``parse(text)`` turns a message into nested plain Python values, without a schema::

    layer { name: "conv1" bottom: "img0" bottom: "img1" param { lr_mult: 1 } }
    -> {"layer": {"name": "conv1", "bottom": ["img0", "img1"], "param": {"lr_mult": 1}}}

* A field written once maps to its value, a field written several times (or with the list
  syntax ``dim: [1, 3]``) to the list of its values in file order. Text format carries no
  schema, so a repeated Caffe field that happens to appear once is a scalar: read such fields
  with ``repeated(message, key)``, which always gives a list.
* Scalars: quoted strings -> ``str`` (adjacent strings concatenated, C escapes decoded);
  integers -> ``int`` (decimal, hex, octal); other numbers, ``inf`` and ``nan`` -> ``float``;
  ``true``/``false`` -> ``bool``; any other identifier (``LINEAR``, ``SUM``, ``GPU``) ->
  ``Enum``, a ``str`` subclass that tells an enum from a quoted string.
* Nested messages ``name { ... }``, ``name: { ... }`` or ``name < ... >`` -> ``dict``.
* ``#`` starts a comment to the end of the line; ``,`` or ``;`` may end a field.

Errors raise ``ValueError`` naming the line and column (and the file, for ``load``).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, List, Tuple, Union

__all__ = ["Enum", "parse", "load", "repeated"]


class Enum(str):
    """An unquoted identifier value (a protobuf enum such as ``LINEAR`` or ``GPU``)."""

    def __repr__(self) -> str:
        return f"Enum({str.__repr__(self)})"


Value = Union[str, int, float, bool, "Message", list]
Message = Dict[str, Value]

_TOKEN = re.compile(r"""
    (?P<space>\s+|\#[^\n]*)
  | (?P<string>"(?:[^"\\\n]|\\.)*"|'(?:[^'\\\n]|\\.)*')
  | (?P<number>-?(?:0[xX][0-9a-fA-F]+|(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?[fF]?))
  | (?P<ident>-?[A-Za-z_][A-Za-z0-9_.]*)
  | (?P<punct>[{}<>:,;\[\]])
""", re.VERBOSE)

_ESCAPES = {"n": "\n", "t": "\t", "r": "\r", "a": "\a", "b": "\b", "f": "\f", "v": "\v",
            "\\": "\\", "'": "'", '"': '"', "?": "?"}
_CLOSING = {"{": "}", "<": ">"}
_BOOLS = {"true": True, "True": True, "t": True, "false": False, "False": False, "f": False}
_SPECIAL_FLOATS = {"inf": float("inf"), "infinity": float("inf"), "nan": float("nan")}


class _Tokens:
    """The token list of a text, with line/column positions for error messages."""

    def __init__(self, text: str):
        self.items: List[Tuple[str, str, int]] = []  # (kind, text, offset)
        self.text = text
        position = 0
        while position < len(text):
            match = _TOKEN.match(text, position)
            if match is None:
                raise ValueError(f"prototxt {self.where(position)}: unexpected character "
                                 f"{text[position]!r}")
            kind = match.lastgroup
            if kind != "space":
                self.items.append((kind, match.group(), position))
            position = match.end()
        self.index = 0

    def where(self, offset: int) -> str:
        line = self.text.count("\n", 0, offset) + 1
        column = offset - (self.text.rfind("\n", 0, offset) + 1) + 1
        return f"line {line}, column {column}"

    def peek(self) -> Tuple[str, str, int]:
        if self.index < len(self.items):
            return self.items[self.index]
        return ("end", "", len(self.text))

    def take(self) -> Tuple[str, str, int]:
        token = self.peek()
        self.index += 1
        return token

    def error(self, what: str) -> ValueError:
        kind, got, offset = self.peek()
        shown = repr(got) if kind != "end" else "end of text"
        return ValueError(f"prototxt {self.where(offset)}: expected {what}, got {shown}")


def _unquote(literal: str) -> str:
    body, out, i = literal[1:-1], [], 0
    while i < len(body):
        char = body[i]
        if char != "\\":
            out.append(char)
            i += 1
            continue
        following = body[i + 1]
        if following in _ESCAPES:
            out.append(_ESCAPES[following])
            i += 2
        elif following in "xX":
            digits = re.match(r"[0-9a-fA-F]{1,2}", body[i + 2:])
            if digits is None:
                raise ValueError(f"bad \\x escape in string {literal}")
            out.append(chr(int(digits.group(), 16)))
            i += 2 + len(digits.group())
        elif following in "01234567":
            digits = re.match(r"[0-7]{1,3}", body[i + 1:]).group()
            out.append(chr(int(digits, 8)))
            i += 1 + len(digits)
        else:
            raise ValueError(f"unknown escape \\{following} in string {literal}")
    return "".join(out)


def _number(literal: str) -> Union[int, float]:
    sign = -1 if literal.startswith("-") else 1
    digits = literal.lstrip("-")
    if digits[:2].lower() == "0x":
        return sign * int(digits, 16)
    if re.fullmatch(r"\d+", digits):
        # Text format reads a leading 0 as octal (C convention), e.g. 010 == 8.
        base = 8 if len(digits) > 1 and digits.startswith("0") else 10
        return sign * int(digits, base)
    return float(literal.rstrip("fF"))


def _scalar(tokens: _Tokens) -> Value:
    kind, text, offset = tokens.peek()
    if kind == "string":
        parts = []
        while tokens.peek()[0] == "string":  # "ab" "cd" is "abcd"
            parts.append(_unquote(tokens.take()[1]))
        return "".join(parts)
    if kind == "number":
        tokens.take()
        try:
            return _number(text)
        except ValueError:
            raise ValueError(f"prototxt {tokens.where(offset)}: bad number {text!r}") from None
    if kind == "ident":
        tokens.take()
        sign = -1.0 if text.startswith("-") else 1.0
        bare = text.lstrip("-")
        if bare.lower() in _SPECIAL_FLOATS:
            return sign * _SPECIAL_FLOATS[bare.lower()]
        if text in _BOOLS:
            return _BOOLS[text]
        if text.startswith("-"):
            raise ValueError(f"prototxt {tokens.where(offset)}: bad value {text!r}")
        return Enum(text)
    raise tokens.error("a value")


def _message_body(tokens: _Tokens, closing: str) -> Message:
    """Fields up to ``closing`` ("" for the end of the text), which is consumed."""
    values: Dict[str, List[Value]] = {}
    listed = set()  # fields written with [a, b] list syntax stay lists even with one value
    while True:
        kind, text, offset = tokens.peek()
        if (closing and kind == "punct" and text == closing) or (not closing and kind == "end"):
            tokens.take()
            break
        if kind == "end":
            raise ValueError(f"prototxt {tokens.where(offset)}: missing {closing!r} (end of text "
                             "inside a message)")
        if kind != "ident" or text.startswith("-"):
            raise tokens.error("a field name")
        name = tokens.take()[1]
        has_colon = tokens.peek()[:2] == ("punct", ":")
        if has_colon:
            tokens.take()
        kind, text, _ = tokens.peek()
        if kind == "punct" and text in _CLOSING:
            tokens.take()
            values.setdefault(name, []).append(_message_body(tokens, _CLOSING[text]))
        elif not has_colon:
            raise tokens.error(f"':' or '{{' after field {name!r}")
        elif kind == "punct" and text == "[":
            tokens.take()
            listed.add(name)
            items = values.setdefault(name, [])
            while tokens.peek()[:2] != ("punct", "]"):
                if tokens.peek()[0] == "punct" and tokens.peek()[1] in _CLOSING:
                    opening = tokens.take()[1]
                    items.append(_message_body(tokens, _CLOSING[opening]))
                else:
                    items.append(_scalar(tokens))
                if tokens.peek()[:2] == ("punct", ","):
                    tokens.take()
                elif tokens.peek()[:2] != ("punct", "]"):
                    raise tokens.error("',' or ']' in a list")
            tokens.take()
        else:
            values.setdefault(name, []).append(_scalar(tokens))
        if tokens.peek()[0] == "punct" and tokens.peek()[1] in ",;":
            tokens.take()
    return {name: items if (len(items) != 1 or name in listed) else items[0]
            for name, items in values.items()}


def parse(text: str) -> Message:
    """The message that protobuf text ``text`` spells, as nested dicts and lists."""
    if not isinstance(text, str):
        raise TypeError(f"prototxt parse expects str, got {type(text).__name__}")
    return _message_body(_Tokens(text), "")


def load(path) -> Message:
    """``parse`` of the file at ``path``; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such prototxt file")
    try:
        return parse(path.read_text(encoding="utf-8"))
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def repeated(message: Message, key: str) -> list:
    """The values of field ``key`` of ``message`` as a list: [] when absent, [v] when written
    once (use it for Caffe's repeated fields: layer, bottom, top, param, coeff, ...)."""
    value = message.get(key, [])
    return value if isinstance(value, list) else [value]
