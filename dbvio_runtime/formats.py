"""The one reader of each data-file format, shared by ``dbvio-run``'s readers and the training
loaders (so training sees what deployment sees): text rows, images, depth maps.  Every failure
names the file and the line.

Real datasets have truncated rows, stray NaNs and unsorted stamps; NumPy's loaders report
them badly (or not at all), so rows are parsed here one by one into
:class:`~dbvio_runtime.errors.DataFormatError` ``(message, path, line)`` (lines 1-based).

* Text rows (:func:`split_rows`, :func:`read_rows`): ``#`` comments and blank lines skipped,
  undecodable bytes replaced (the row then fails its own check, naming the line).
* Images (:func:`imread_rgb`, :func:`decode_image_bytes`): decoded as stored
  (``IMREAD_UNCHANGED``: no EXIF rotation, so pixels stay in the calibrated sensor frame), then
  uint8 RGB: grey replicated, 16 bit scaled to 8 (high byte), BGR(A) reordered, alpha dropped.
* Depth maps (:func:`read_depth_file`, :func:`depth_metres`): ``.npy`` 2-D float metres,
  16-bit PNG millimetres, float TIFF/EXR metres; always float32 metres out.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import DataFormatError

#: depth images store millimetres in uint16 (EuRoC depth0, KITTI depth_2, ROS 16UC1)
MM_PER_M = np.float32(1000.0)


def require_file(path: Path, what: str = "file") -> Path:
    if not path.is_file():
        raise DataFormatError(f"missing {what} (not found)", path)
    return path


def require_dir(path: Path, what: str = "folder") -> Path:
    if not path.is_dir():
        raise DataFormatError(f"missing {what} (not found)", path)
    return path


# --------------------------------------------------------------------------- text rows


def split_rows(path: Path, delimiter: str | None = None, comment: str = "#") -> tuple[list[list[str]], list[int]]:
    """Non-empty, non-comment lines split into stripped fields (a trailing delimiter adds no
    field); returns (rows, 1-based line numbers).  No column checks: see :func:`read_rows`."""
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
            rows.append(fields)
            lines.append(ln)
    if not rows:
        raise DataFormatError("no data rows", path)
    return rows, lines


def read_rows(
    path: Path, num_cols: int, delimiter: str | None = None, min_cols: bool = False, comment: str = "#",
    dropped: list[tuple[int, str]] | None = None, what: str = "",
) -> tuple[list[list[str]], list[int]]:
    """:func:`split_rows` with ``num_cols`` fields a row; returns (rows, 1-based line numbers).

    ``min_cols``: rows may carry more than ``num_cols`` fields (extra ones are dropped).
    ``dropped``: when given, a row with too few / too many fields (a truncated record) is skipped
    and ``(line, reason)`` appended to it instead of raising -- for streams where the caller
    splits the sequence at the hole (the training loaders), never silently.
    ``what``: the kind of row, named in the error (``"TUM"``: ``TUM row: expected 8 fields, ...``).
    """
    rows, lines = [], []
    for fields, ln in zip(*split_rows(path, delimiter, comment)):
        if len(fields) < num_cols or (not min_cols and len(fields) != num_cols):
            if dropped is not None:
                dropped.append((ln, f"{len(fields)} of {num_cols} fields (truncated row)"))
                continue
            raise DataFormatError(
                f"{what + ' row: ' if what else ''}expected {num_cols}{' or more' if min_cols else ''} fields, "
                f"got {len(fields)} (truncated row?)",
                path,
                ln,
            )
        rows.append(fields[:num_cols])
        lines.append(ln)
    if not rows:
        raise DataFormatError("no data rows", path)
    return rows, lines


def parse_floats(path: Path, rows: list[list[str]], lines: list[int], start_col: int = 0) -> NDArray[np.float64]:
    """Fields ``start_col:`` of every row as finite float64 ``(n, cols)``."""
    out = np.empty((len(rows), len(rows[0]) - start_col))
    for r, (fields, ln) in enumerate(zip(rows, lines)):
        try:
            vals = [float(x) for x in fields[start_col:]]
        except ValueError as e:
            raise DataFormatError(f"non-numeric value: {e}", path, ln) from None
        if len(vals) != out.shape[1]:
            raise DataFormatError(f"expected {out.shape[1] + start_col} fields, got {len(fields)}", path, ln)
        if not all(np.isfinite(vals)):
            raise DataFormatError("non-finite value (NaN or Inf) in row", path, ln)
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
        raise DataFormatError(f"timestamps not strictly increasing ({t[i]} after {t[i - 1]}; each must "
                              "increase strictly)", path, lines[i])


# --------------------------------------------------------------------------- depth maps


def depth_metres(d: NDArray, path: Path | None = None, what: str = "depth image") -> NDArray[np.float32]:
    """A decoded depth map -> float32 ``(H, W)`` metres: uint16 is millimetres (0 stays 0, no
    reading), floats are metres already; anything else is refused naming ``path``."""
    if d.ndim != 2:
        raise DataFormatError(f"{what} must be single-channel (H, W), got shape {tuple(d.shape)}", path)
    if d.dtype == np.uint16:
        return d.astype(np.float32) / MM_PER_M
    if d.dtype.kind == "f":
        return d.astype(np.float32)
    raise DataFormatError(f"{what} dtype {d.dtype}: expected uint16 millimetres or float metres", path)


def read_depth_file(path: Path, expected_hw: tuple[int, int] | None = None) -> NDArray[np.float32]:
    """A depth map file in metres: ``.npy`` (2-D float, metres), 16-bit PNG (millimetres) or float
    TIFF/EXR (metres) -- EuRoC ``depth0``, KITTI ``depth_2``, ``dbvio-depth``'s output.

    ``.npy`` files are loaded without pickle (a pickled payload is refused, never run).
    ``expected_hw``: the frame's ``(H, W)``; a map of another shape is refused naming the file (a
    map at another resolution would be stretched onto the frame, silently misaligned).
    """
    if not path.is_file():
        raise DataFormatError("missing depth file", path)
    if path.suffix == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise DataFormatError(f"unreadable depth .npy: {e}", path) from None
        if d.dtype.kind != "f" or d.ndim != 2:
            raise DataFormatError(f"depth .npy must be a 2-D float array in metres, got {d.dtype} {d.shape}", path)
        d = d.astype(np.float32)
    else:
        import cv2

        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DataFormatError("cannot read depth image (corrupt or not an image)", path)
        d = depth_metres(raw, path)
    if expected_hw is not None and tuple(d.shape) != tuple(expected_hw):
        raise DataFormatError(f"depth map of shape {tuple(d.shape)}, but its frame is {tuple(expected_hw)} (H, W): "
                              "one depth map per frame, in the frame's pixels", path)
    return d


# --------------------------------------------------------------------------- images


def as_rgb8(img: NDArray) -> NDArray[np.uint8]:
    """An image as OpenCV decodes it unchanged (grey, BGR, BGRA; 8 or 16 bit) -> uint8 ``(H, W, 3)`` RGB."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, 2::-1]) if img.shape[2] >= 3 else np.repeat(img[:, :, :1], 3, axis=2)


def _check_decoded(img: NDArray | None, path: Path | None, what: str) -> NDArray:
    if img is None:
        raise DataFormatError(f"cannot read {what}: cannot decode it (corrupt or not an image)", path)
    if img.dtype not in (np.uint8, np.uint16):
        raise DataFormatError(f"cannot read {what}: {img.dtype} pixels, expected 8 or 16 bit", path)
    return img


def imread_rgb(path: Path) -> NDArray[np.uint8]:
    """An image file as uint8 ``(H, W, 3)`` RGB (see the module docstring for the conversions)."""
    import cv2

    if not path.is_file():
        raise DataFormatError("cannot read image: missing image file", path)
    return as_rgb8(_check_decoded(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), path, "image"))


def decode_image_bytes(data: bytes, path: Path | None = None, what: str = "image") -> NDArray[np.uint8]:
    """An encoded image (PNG, JPEG, ... bytes, e.g. a ROS ``CompressedImage``) as :func:`imread_rgb` reads a file."""
    import cv2

    buf = np.frombuffer(data, np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    return as_rgb8(_check_decoded(img, path, what))
