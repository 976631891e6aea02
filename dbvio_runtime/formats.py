"""Text-file parsing shared by the loaders (the training side's and ``dbvio-run``'s): every failure
names the file and the line.

Real datasets have truncated rows, stray NaNs and unsorted stamps; NumPy's loaders report
them badly (or not at all), so rows are parsed here one by one into
:class:`~dbvio_runtime.errors.DataFormatError` ``(message, path, line)`` (lines 1-based).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import DataFormatError


def require_file(path: Path, what: str = "file") -> Path:
    if not path.is_file():
        raise DataFormatError(f"missing {what}", path)
    return path


def require_dir(path: Path, what: str = "folder") -> Path:
    if not path.is_dir():
        raise DataFormatError(f"missing {what}", path)
    return path


def read_rows(
    path: Path, num_cols: int, delimiter: str | None = None, min_cols: bool = False, comment: str = "#",
    dropped: list[tuple[int, str]] | None = None,
) -> tuple[list[list[str]], list[int]]:
    """Split non-empty, non-comment lines into fields; returns (rows, 1-based line numbers).

    ``min_cols``: rows may carry more than ``num_cols`` fields (extra ones are dropped).
    ``dropped``: when given, a row with too few / too many fields (a truncated record) is skipped
    and ``(line, reason)`` appended to it instead of raising -- for streams where the caller
    splits the sequence at the hole (the training loaders), never silently.
    """
    require_file(path)
    rows, lines = [], []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for ln, raw in enumerate(f, start=1):
            s = raw.strip()
            if not s or s.startswith(comment):
                continue
            fields = [x.strip() for x in (s.split(delimiter) if delimiter else s.split())]
            if fields and fields[-1] == "" and delimiter:
                fields = fields[:-1]
            if len(fields) < num_cols or (not min_cols and len(fields) != num_cols):
                if dropped is not None:
                    dropped.append((ln, f"{len(fields)} of {num_cols} fields (truncated row)"))
                    continue
                raise DataFormatError(
                    f"expected {'at least ' if min_cols else ''}{num_cols} fields, got {len(fields)} (truncated row?)",
                    path,
                    ln,
                )
            rows.append(fields[:num_cols])
            lines.append(ln)
    if not rows:
        raise DataFormatError("no data rows", path)
    return rows, lines


def parse_floats(path: Path, rows: list[list[str]], lines: list[int], start_col: int = 0) -> NDArray[np.float64]:
    out = np.empty((len(rows), len(rows[0]) - start_col))
    for r, (fields, ln) in enumerate(zip(rows, lines)):
        try:
            vals = [float(x) for x in fields[start_col:]]
        except ValueError as e:
            raise DataFormatError(f"not a number: {e}", path, ln) from None
        if not all(np.isfinite(vals)):
            raise DataFormatError("row holds NaN or Inf", path, ln)
        out[r] = vals
    return out


def read_number_rows(
    path: Path, num_cols: int, delimiter: str | None = None, min_cols: bool = False
) -> NDArray[np.float64]:
    """All rows as finite float64 ``(n, num_cols)``."""
    rows, lines = read_rows(Path(path), num_cols, delimiter, min_cols)
    return parse_floats(Path(path), rows, lines)


def parse_ns(path: Path, rows: list[list[str]], lines: list[int], col: int = 0) -> NDArray[np.int64]:
    """Integer nanosecond timestamps (exact: never via float), checked strictly increasing."""
    out = np.empty(len(rows), dtype=np.int64)
    for r, (fields, ln) in enumerate(zip(rows, lines)):
        try:
            out[r] = int(fields[col])
        except ValueError:
            raise DataFormatError(f"timestamp {fields[col]!r} is not an integer [ns]", path, ln) from None
    check_increasing(path, out, lines)
    return out


def check_increasing(path: Path, t: NDArray, lines: list[int]) -> None:
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise DataFormatError(f"timestamps not strictly increasing ({t[i]} after {t[i - 1]})", path, lines[i])


def read_depth_file(path: Path, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
    """A depth map file: ``.npy`` float32 metres, or 16-bit ``.png`` millimetres (EuRoC depth0, KITTI depth_2).

    ``expected_hw``: the frame's ``(H, W)``; a map of another shape is refused naming the file (a
    map at another resolution would be stretched onto the frame, silently misaligned).
    """
    if not path.is_file():
        raise DataFormatError("missing depth file", path)
    if path.suffix == ".npy":
        try:
            d = np.load(path)
        except (ValueError, OSError) as e:
            raise DataFormatError(f"cannot read depth .npy: {e}", path) from None
        d = np.asarray(d, dtype=np.float32)
    else:
        import cv2

        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if d is None or d.dtype != np.uint16:
            raise DataFormatError("depth PNG must be 16-bit millimetres", path)
        d = d.astype(np.float32) * np.float32(1e-3)
    if expected_hw is not None and tuple(d.shape) != tuple(expected_hw):
        raise DataFormatError(f"depth map of shape {tuple(d.shape)}, but its frame is {tuple(expected_hw)} (H, W): "
                              "one depth map per frame, in the frame's pixels", path)
    return d


def imread_rgb(path: Path) -> np.ndarray:
    """An image file as uint8 ``(H, W, 3)`` RGB (grey replicated, 16 bit scaled to 8, BGR(A) reordered)."""
    import cv2

    if not path.is_file():
        raise DataFormatError("missing image", path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataFormatError("cannot decode image (corrupt or not an image)", path)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, 2::-1]) if img.shape[2] >= 3 else np.repeat(img[:, :, :1], 3, axis=2)
