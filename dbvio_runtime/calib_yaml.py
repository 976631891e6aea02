"""A strict reader of the YAML subset calibration files use (Kalibr camchains, EuRoC sensor.yaml).

Why not PyYAML: the runtime depends on onnxruntime, NumPy and OpenCV only, and OpenCV's
``FileStorage`` refuses Kalibr's files (block sequences of flow lists).  Calibration files use
a small subset: block mappings (``key: value`` / ``key:`` + an indented block), block
sequences (``- item``, also at the key's own indentation as Kalibr writes them), flow lists
``[a, b, [c, d]]`` (which may span lines, as in EuRoC's ``T_BS``), scalars (numbers,
``true``/``false``, ``null``/``~``, plain or quoted strings), ``#`` comments, ``%`` directives
and ``---``.  Anything else (anchors, flow mappings, multi-document files, block scalars)
raises :class:`~dbvio_runtime.errors.CalibrationError` naming the file and line, never a
silently wrong value.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from .errors import CalibrationError

_KEY = re.compile(r"^([A-Za-z0-9_.\-/]+|\"[^\"]*\"|'[^']*')\s*:(?:\s+(.*))?$")


def _strip_comment(line: str) -> str:
    """Drop a ``#`` comment that is outside quotes (at line start or after whitespace)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
    return line


def _logical_lines(text: str, path: Path | None) -> list[tuple[int, str, int]]:
    """``(indent, text, line number)`` per logical line; flow lists spanning lines are joined."""
    out: list[tuple[int, str, int]] = []
    pending: tuple[int, str, int] | None = None
    for ln, raw in enumerate(text.splitlines(), start=1):
        if "\t" in raw[: len(raw) - len(raw.lstrip())]:
            raise CalibrationError("tab in indentation is not YAML", path, line=ln)
        body = _strip_comment(raw).rstrip()
        if pending is not None:
            ind, acc, start = pending
            acc += " " + body.strip()
            if acc.count("[") <= acc.count("]"):
                out.append((ind, acc, start))
                pending = None
            else:
                pending = (ind, acc, start)
            continue
        stripped = body.strip()
        if not stripped or stripped.startswith("%") or stripped == "---":
            continue
        if stripped in ("...",) or stripped.startswith("--- "):
            raise CalibrationError("multi-document YAML is not supported", path, line=ln)
        indent = len(body) - len(body.lstrip(" "))
        if stripped.count("[") > stripped.count("]"):
            pending = (indent, stripped, ln)
        else:
            out.append((indent, stripped, ln))
    if pending is not None:
        raise CalibrationError("unterminated flow list '['", path, line=pending[2])
    return out


def _split_flow(body: str, path: Path | None, ln: int) -> list[str]:
    items, depth, cur, quote = [], 0, [], None
    for ch in body:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
            if depth < 0:
                raise CalibrationError("unbalanced ']'", path, line=ln)
        elif ch == "," and depth == 0:
            items.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    last = "".join(cur).strip()
    if last or items:
        items.append(last)
    if any(not it for it in items):
        raise CalibrationError("empty item in a flow list", path, line=ln)
    return items


def _scalar(text: str, path: Path | None, ln: int) -> Any:
    s = text.strip()
    if s.startswith("["):
        if not s.endswith("]"):
            raise CalibrationError(f"malformed flow list {s!r}", path, line=ln)
        return [_scalar(it, path, ln) for it in _split_flow(s[1:-1], path, ln)]
    if s.startswith(("{", "&", "*", "|", ">", "!")):
        raise CalibrationError(f"unsupported YAML construct {s[:20]!r} (flow mappings, anchors, tags, "
                               "block scalars)", path, line=ln)
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "\"'":
        return s[1:-1]
    low = s.lower()
    if low in ("null", "~", ""):
        return None
    if low == "true":
        return True
    if low == "false":
        return False
    try:
        return int(s)
    except ValueError:
        pass
    try:
        return float(s)
    except ValueError:
        return s


def _parse_block(lines: list[tuple[int, str, int]], i: int, indent: int, path: Path | None) -> tuple[Any, int]:
    if lines[i][1].startswith("- ") or lines[i][1] == "-":
        seq: list[Any] = []
        while i < len(lines) and lines[i][0] == indent and (lines[i][1].startswith("- ") or lines[i][1] == "-"):
            item, ln = lines[i][1][1:].strip(), lines[i][2]
            if item:
                if _KEY.match(item) and not item.startswith("["):
                    raise CalibrationError("mappings inside sequence items are not supported", path, line=ln)
                seq.append(_scalar(item, path, ln))
                i += 1
            elif i + 1 < len(lines) and lines[i + 1][0] > indent:
                val, i = _parse_block(lines, i + 1, lines[i + 1][0], path)
                seq.append(val)
            else:
                seq.append(None)
                i += 1
        return seq, i
    mapping: dict[str, Any] = {}
    while i < len(lines) and lines[i][0] == indent:
        _, text, ln = lines[i]
        m = _KEY.match(text)
        if m is None:
            raise CalibrationError(f"expected 'key: value', got {text[:40]!r}", path, line=ln)
        key = m.group(1).strip("\"'")
        if key in mapping:
            raise CalibrationError(f"duplicate key {key!r}", path, key=key, line=ln)
        rest = m.group(2)
        i += 1
        if rest is not None and rest.strip():
            mapping[key] = _scalar(rest, path, ln)
        elif i < len(lines) and (lines[i][0] > indent or (lines[i][0] == indent and lines[i][1].startswith("-"))):
            mapping[key], i = _parse_block(lines, i, lines[i][0], path)
        else:
            mapping[key] = None
    if i < len(lines) and lines[i][0] > indent:
        raise CalibrationError("unexpected indentation", path, line=lines[i][2])
    return mapping, i


def parse_calib_yaml(text: str, path: str | Path | None = None) -> dict[str, Any]:
    """Parse the calibration YAML subset; the top level must be a mapping."""
    p = None if path is None else Path(path)
    lines = _logical_lines(text, p)
    if not lines:
        raise CalibrationError("empty YAML document", p)
    if lines[0][0] != 0:
        raise CalibrationError("the document must start at column 0", p, line=lines[0][2])
    doc, i = _parse_block(lines, 0, 0, p)
    if i != len(lines):
        raise CalibrationError("unexpected content (indentation?)", p, line=lines[i][2])
    if not isinstance(doc, dict):
        raise CalibrationError("the top level must be a mapping", p)
    return doc


def read_calib_yaml(path: str | Path) -> dict[str, Any]:
    """Read and parse a calibration YAML file (errors name the file)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise CalibrationError(f"cannot read: {e.strerror or e}", p) from None
    except UnicodeDecodeError:
        raise CalibrationError("not UTF-8 text", p) from None
    return parse_calib_yaml(text, p)
