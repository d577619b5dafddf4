"""PLY files (ASCII, binary little- and big-endian): the format of BOP's object models.

``read_ply`` returns every element with its properties as NumPy arrays; ``write_ply`` writes
points with optional normals, colours and triangles. Errors name the file and the header line
or element that is wrong.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from jaxell.data._files import require_file
from jaxell.io import write_bytes_atomic

__all__ = ["PlyData", "read_ply", "write_ply"]

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclasses.dataclass
class PlyData:
    """The contents of a PLY file.

    **Fields:** `elements`: element name → {property name → array}; a list property is an
    ``(count, k)`` int array when every entry has ``k`` items, else a list of arrays.
    `format`: ``ascii``, ``binary_little_endian`` or ``binary_big_endian``. `comments`.
    """

    elements: dict[str, dict[str, np.ndarray | list]]
    format: str
    comments: list[str]

    def _vertex(self, *names):
        v = self.elements.get("vertex", {})
        if all(n in v for n in names):
            return np.stack([np.asarray(v[n]) for n in names], axis=-1)
        return None

    @property
    def points(self) -> np.ndarray:
        """Vertex positions ``(n, 3)`` float64, in the file's unit (mm for BOP)."""
        p = self._vertex("x", "y", "z")
        if p is None:
            raise ValueError("PLY has no vertex element with x, y, z")
        return p.astype(np.float64)

    @property
    def normals(self) -> np.ndarray | None:
        n = self._vertex("nx", "ny", "nz")
        return None if n is None else n.astype(np.float64)

    @property
    def colors(self) -> np.ndarray | None:
        """Vertex colours ``(n, 3)`` uint8, or None."""
        c = self._vertex("red", "green", "blue")
        return None if c is None else c.astype(np.uint8)

    @property
    def faces(self) -> np.ndarray | list | None:
        f = self.elements.get("face", {})
        for name in ("vertex_indices", "vertex_index"):
            if name in f:
                return f[name]
        return None


@dataclasses.dataclass
class _Element:
    name: str
    count: int
    line: int
    props: list[tuple[str, str, str | None]]  # (name, type, list count type or None)


def _parse_header(path: Path, data: bytes):
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or data[3:4] not in (b"\n", b"\r"):
        raise ValueError(f"{path}: line 1: not a PLY file (the first line must be 'ply')")
    if end < 0:
        raise ValueError(f"{path}: PLY header has no 'end_header' line (truncated?)")
    stop = data.find(b"\n", end)
    if stop < 0:
        raise ValueError(f"{path}: PLY header ends without a newline after 'end_header'")
    try:
        lines = data[:stop].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: PLY header is not ASCII text") from None
    fmt, comments, elements = None, [], []
    for n, raw in enumerate(lines[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("obj_info",):
            continue
        key = words[0]
        if key == "comment":
            comments.append(raw.partition(" ")[2])
        elif key == "format":
            if len(words) != 3 or words[1] not in _FORMATS:
                raise ValueError(f"{path}: line {n}: unknown PLY format {raw.strip()!r}")
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise ValueError(f"{path}: line {n}: bad element line {raw.strip()!r}")
            elements.append(_Element(words[1], int(words[2]), n, []))
        elif key == "property":
            if not elements:
                raise ValueError(f"{path}: line {n}: property before any element")
            if len(words) == 5 and words[1] == "list":
                ctype, itype, name = words[2:]
                if ctype not in _TYPES or itype not in _TYPES:
                    raise ValueError(f"{path}: line {n}: unknown PLY type in {raw.strip()!r}")
                elements[-1].props.append((name, _TYPES[itype], _TYPES[ctype]))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1].props.append((words[2], _TYPES[words[1]], None))
            else:
                raise ValueError(f"{path}: line {n}: bad property line {raw.strip()!r}")
        elif key == "end_header":
            break
        else:
            raise ValueError(f"{path}: line {n}: unexpected PLY header line {raw.strip()!r}")
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no 'format' line")
    return fmt, comments, elements, stop + 1, len(lines)


def _read_ascii(path, text_lines, first_line, elements):
    out, pos = {}, 0
    for el in elements:
        rows = text_lines[pos : pos + el.count]
        if len(rows) < el.count:
            raise ValueError(
                f"{path}: element {el.name!r} declares {el.count} entries but the file ends "
                f"after {len(rows)} (truncated?)"
            )
        start_line = first_line + pos
        pos += el.count
        if all(p[2] is None for p in el.props):
            tokens = [r.split() for r in rows]
            for k, t in enumerate(tokens):
                if len(t) != len(el.props):
                    raise ValueError(
                        f"{path}: line {start_line + k}: expected {len(el.props)} values for "
                        f"element {el.name!r}, got {len(t)}"
                    )
            try:
                arr = np.array(tokens, dtype=np.float64).reshape(el.count, len(el.props))
            except ValueError:
                bad = next(k for k, t in enumerate(tokens) if not _all_numbers(t))
                raise ValueError(f"{path}: line {start_line + bad}: non-numeric value") from None
            out[el.name] = {p[0]: arr[:, i].astype(p[1]) for i, p in enumerate(el.props)}
            continue
        cols: dict[str, list] = {p[0]: [] for p in el.props}
        for k, r in enumerate(rows):
            t = r.split()
            try:
                i = 0
                for name, _dtype, ctype in el.props:
                    if ctype is None:
                        cols[name].append(float(t[i]))
                        i += 1
                    else:
                        m = int(t[i])
                        if m < 0 or len(t) < i + 1 + m:
                            raise IndexError
                        cols[name].append(np.asarray(t[i + 1 : i + 1 + m], dtype=np.float64))
                        i += 1 + m
                if i != len(t):
                    raise IndexError
            except (IndexError, ValueError):
                raise ValueError(
                    f"{path}: line {start_line + k}: malformed entry of element {el.name!r}"
                ) from None
        out[el.name] = {}
        for name, dtype, ctype in el.props:
            out[el.name][name] = (
                np.asarray(cols[name], dtype=dtype) if ctype is None else _pack(cols[name], dtype)
            )
    return out


def _all_numbers(tokens):
    try:
        [float(t) for t in tokens]
        return True
    except ValueError:
        return False


def _pack(items, dtype):
    """A list of 1-D arrays as ``(n, k)`` when all have length ``k``, else a list."""
    lengths = {len(x) for x in items}
    if len(lengths) <= 1:
        k = lengths.pop() if lengths else 0
        return np.asarray(items, dtype=dtype).reshape(len(items), k)
    return [np.asarray(x, dtype=dtype) for x in items]


def _read_binary(path, data, offset, elements, endian):
    out = {}
    for el in elements:
        if all(p[2] is None for p in el.props):
            dt = np.dtype([(p[0], endian + p[1]) for p in el.props])
            need = dt.itemsize * el.count
            if len(data) - offset < need:
                raise ValueError(
                    f"{path}: element {el.name!r} needs {need} bytes ({el.count} entries) but "
                    f"only {len(data) - offset} remain (truncated?)"
                )
            arr = np.frombuffer(data, dt, el.count, offset)
            offset += need
            out[el.name] = {p[0]: arr[p[0]].astype(p[1]) for p in el.props}
            continue
        out[el.name], offset = _read_binary_lists(path, data, offset, el, endian)
    if offset != len(data):
        # Trailing bytes are tolerated by most readers; a shorter file is not (handled above).
        pass
    return out


def _read_binary_lists(path, data, offset, el, endian):
    """Elements with list properties; fast path when every list has the same length."""

    def truncated():
        return ValueError(
            f"{path}: element {el.name!r} is truncated (fewer than {el.count} entries)"
        )

    # Fast path: one list property with a constant count (triangle meshes).
    if len(el.props) == 1 and el.count > 0:
        name, itype, ctype = el.props[0]
        csize = np.dtype(ctype).itemsize
        if len(data) - offset < csize:
            raise truncated()
        k = int(np.frombuffer(data, endian + ctype, 1, offset)[0])
        if k >= 0:
            dt = np.dtype([("n", endian + ctype), ("v", endian + itype, (k,))])
            if len(data) - offset >= dt.itemsize * el.count:
                arr = np.frombuffer(data, dt, el.count, offset)
                if np.all(arr["n"] == k):
                    return {name: arr["v"].astype(itype)}, offset + dt.itemsize * el.count
    cols: dict[str, list] = {p[0]: [] for p in el.props}
    for _ in range(el.count):
        for name, itype, ctype in el.props:
            if ctype is None:
                size = np.dtype(itype).itemsize
                if len(data) - offset < size:
                    raise truncated()
                cols[name].append(np.frombuffer(data, endian + itype, 1, offset)[0])
                offset += size
            else:
                csize = np.dtype(ctype).itemsize
                if len(data) - offset < csize:
                    raise truncated()
                m = int(np.frombuffer(data, endian + ctype, 1, offset)[0])
                offset += csize
                size = np.dtype(itype).itemsize * m
                if m < 0 or len(data) - offset < size:
                    raise truncated()
                cols[name].append(np.frombuffer(data, endian + itype, m, offset).astype(itype))
                offset += size
    res = {}
    for name, itype, ctype in el.props:
        res[name] = (
            np.asarray(cols[name], dtype=itype) if ctype is None else _pack(cols[name], itype)
        )
    return res, offset


def read_ply(path: str | os.PathLike) -> PlyData:
    """Read an ASCII or binary PLY file.

    ``FileNotFoundError`` if absent; ``ValueError`` naming the file and the header line (or the
    element) for anything that is not a well-formed PLY: a missing ``ply`` magic line, an unknown
    format or type, or data shorter than the header declares.
    """
    path = require_file(path, "PLY file")
    data = path.read_bytes()
    fmt, comments, elements, offset, n_header = _parse_header(path, data)
    if fmt == "ascii":
        try:
            text = data[offset:].decode("ascii")
        except UnicodeDecodeError as e:
            raise ValueError(
                f"{path}: ASCII PLY body has a non-ASCII byte at offset {offset + e.start}"
            ) from None
        lines = text.splitlines()
        while lines and not lines[-1].strip():
            lines.pop()
        parsed = _read_ascii(path, lines, n_header + 1, elements)
    else:
        parsed = _read_binary(path, data, offset, elements, _FORMATS[fmt])
    _check_values(path, parsed)
    return PlyData(parsed, fmt, comments)


def _check_values(path: Path, parsed: dict) -> None:
    """Vertex coordinates must be finite and face indices name vertices: a NaN vertex would
    make every ADD of the model NaN, an index past the end a crash far from the file."""
    vertex = parsed.get("vertex", {})
    for name in ("x", "y", "z"):
        v = vertex.get(name)
        if v is not None and np.asarray(v).dtype.kind == "f" and not np.all(np.isfinite(v)):
            i = int(np.flatnonzero(~np.isfinite(v))[0])
            raise ValueError(f"{path}: vertex {i} has a non-finite {name} ({v[i]!r})")
    n = len(next(iter(vertex.values()))) if vertex else 0
    for name in ("vertex_indices", "vertex_index"):
        f = parsed.get("face", {}).get(name)
        if f is None:
            continue
        flat = np.concatenate([np.ravel(x) for x in f]) if isinstance(f, list) else np.ravel(f)
        bad = (flat < 0) | (flat >= n)
        if bad.any():
            raise ValueError(
                f"{path}: a face names vertex {int(flat[np.argmax(bad)])}, but there are {n}"
            )


_WRITE_TYPES = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int", "u4": "uint"}


def write_ply(
    path: str | os.PathLike,
    points: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    binary: bool = True,
    comments: tuple[str, ...] = (),
) -> Path:
    """Write points ``(n, 3)`` (+ normals ``(n, 3)``, uint8 colours ``(n, 3)``, triangles
    ``(m, 3)``) as PLY, binary little-endian by default; atomically.
    """
    points = np.asarray(points, np.float32)
    n = points.shape[0]
    cols = [("x", points[:, 0]), ("y", points[:, 1]), ("z", points[:, 2])]
    if normals is not None:
        nrm = np.asarray(normals, np.float32)
        cols += [("nx", nrm[:, 0]), ("ny", nrm[:, 1]), ("nz", nrm[:, 2])]
    if colors is not None:
        c = np.asarray(colors, np.uint8)
        cols += [("red", c[:, 0]), ("green", c[:, 1]), ("blue", c[:, 2])]
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    header += [f"comment {c}" for c in comments]
    header.append(f"element vertex {n}")
    header += [f"property {_WRITE_TYPES[a.dtype.str[1:]]} {name}" for name, a in cols]
    faces_arr = None if faces is None else np.asarray(faces, np.int32).reshape(-1, 3)
    if faces_arr is not None:
        header += [f"element face {len(faces_arr)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    if binary:
        dt = np.dtype([(name, "<" + a.dtype.str[1:]) for name, a in cols])
        rec = np.empty(n, dt)
        for name, a in cols:
            rec[name] = a
        body = rec.tobytes()
        if faces_arr is not None:
            fdt = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
            f = np.empty(len(faces_arr), fdt)
            f["n"] = 3
            f["v"] = faces_arr
            body += f.tobytes()
    else:
        fmt = " ".join("%d" if a.dtype.kind in "ui" else "%.6g" for _, a in cols)
        rows = [fmt % tuple(a[i] for _, a in cols) for i in range(n)]
        if faces_arr is not None:
            rows += [f"3 {a} {b} {c}" for a, b, c in faces_arr]
        body = ("\n".join(rows) + "\n").encode("ascii") if rows else b""
    return write_bytes_atomic(path, head + body)
