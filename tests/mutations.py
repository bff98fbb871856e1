"""Hypothesis strategies that damage inputs the way users and disks do, for the loaders'
property tests: any JSON/TOML value put where another was, keys dropped or added, text
truncated or overwritten, bytes flipped. The loaders must answer each with success or one
clean line (their own error type), never another exception."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

from hypothesis import strategies as st

# scalars that break naive code: wrong types, NaN/inf, huge and negative numbers, empties
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, -1, 1, 2**63, 10**400]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, 1e6, -1e6, 1e-30]),
    st.text(max_size=8),
    st.sampled_from(["", "ten", "nan", "needle-mj/dataset/1", "lstm", "\x00", "é"]),
)
json_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
    st.text(max_size=6), inner, max_size=3), max_leaves=6)


def paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    """Every location in a JSON-like tree (dict keys and list indices), root excluded."""
    out = []
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, list):
        items = enumerate(obj)
    else:
        return out
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(paths(v, prefix + (k,)))
    return out


@st.composite
def mutated_tree(draw, tree: Any) -> Any:
    """`tree` with one to three edits: a value replaced, a key deleted, a key added."""
    obj = copy.deepcopy(tree)
    for _ in range(draw(st.integers(1, 3))):
        locs = paths(obj)
        kind = draw(st.sampled_from(["replace", "delete", "add"]))
        if not locs or kind == "add":
            parents = [()] + [p for p in locs if isinstance(_get(obj, p), dict)]
            parent = _get(obj, draw(st.sampled_from(parents)))
            if isinstance(parent, dict):
                parent[draw(st.text(min_size=1, max_size=8))] = draw(json_values)
            continue
        loc = draw(st.sampled_from(locs))
        parent = _get(obj, loc[:-1])
        if kind == "delete":
            del parent[loc[-1]]
        else:
            parent[loc[-1]] = draw(json_values)
    return obj


def _get(obj: Any, loc: tuple) -> Any:
    for k in loc:
        obj = obj[k]
    return obj


@st.composite
def mutated_bytes(draw, data: bytes) -> bytes:
    """`data` truncated, with a span overwritten, or with bytes flipped."""
    kind = draw(st.sampled_from(["truncate", "overwrite", "flip", "insert"]))
    n = len(data)
    at = draw(st.integers(0, max(n - 1, 0)))
    if kind == "truncate":
        return data[:at]
    if kind == "overwrite":
        junk = draw(st.binary(min_size=1, max_size=16))
        return data[:at] + junk + data[at + len(junk):]
    if kind == "insert":
        return data[:at] + draw(st.binary(min_size=1, max_size=16)) + data[at:]
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        out[draw(st.integers(0, max(n - 1, 0)))] ^= draw(st.integers(1, 255))
    return bytes(out)


# ------------------------------------------------------------------------------ TOML
def _toml_key(k: str) -> str:
    return k if k and all(c.isascii() and (c.isalnum() or c in "-_") for c in k) else _toml_value(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        # a JSON string is a TOML basic string, once DEL is escaped too (non-BMP characters stay
        # literal: TOML has no surrogate-pair escapes)
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None) + "}"
    raise TypeError(type(v))


def to_toml(tree: dict[str, Any]) -> str:
    """A TOML document of `tree`, every table written inline (TOML has no null: None
    entries are left out, which makes them missing keys)."""
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in tree.items() if v is not None)
