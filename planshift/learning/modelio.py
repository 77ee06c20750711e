"""The on-disk model format: one ``.npz`` of plain arrays and a JSON header, no pickle.

Layout: every array of every component is stored under ``"<component>/<name>"``;
the header ``__meta__`` (UTF-8 JSON as a uint8 array) holds the format name and
version, every non-array value (the ``tree``: scene, settings, statistics, …),
and a SHA-256 over the tree (its canonical JSON) and all arrays (name, dtype,
shape, bytes).  Loading uses ``allow_pickle=False`` and rejects a wrong format
or version, a truncated file and any change to an array or to a header value.

Version 1 files (written before the header was covered) still load: their
checksum covers the arrays only.  A version 2 file relabelled as version 1 does
not, since its checksum is not the arrays-only one.
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from typing import Any

import numpy as np

from planshift.errors import ModelFormatError

FORMAT = "planshift-model"
VERSION = 2
READABLE = (1, 2)  # 1: the checksum covers the arrays only; 2: the header's tree too


def _canonical(tree: Any) -> bytes:
    """The tree as JSON with sorted keys and no spaces: what a reader re-derives from the header."""
    return json.dumps(tree, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _digest(arrays: dict[str, np.ndarray], tree: Any = None, *, version: int = VERSION) -> str:
    h = hashlib.sha256()
    if version >= 2:
        h.update(b"tree\0")
        h.update(_canonical(tree))
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def split(tree: dict[str, Any], prefix: str = "") -> tuple[dict, dict[str, np.ndarray]]:
    """Separate a nested dict into JSON-able values and arrays (arrays named by path)."""
    meta: dict[str, Any] = {}
    arrays: dict[str, np.ndarray] = {}
    for k, v in tree.items():
        path = f"{prefix}{k}"
        if isinstance(v, dict):
            m, a = split(v, path + "/")
            meta[k] = m
            arrays.update(a)
        elif isinstance(v, np.ndarray):
            if v.dtype == object:
                raise ModelFormatError(f"{path}: object arrays cannot be saved")
            arrays[path] = v
            meta[k] = {"__array__": path}
        elif isinstance(v, (np.floating, np.integer, np.bool_)):
            meta[k] = v.item()
        else:
            meta[k] = v
    return meta, arrays


def join(meta: Any, arrays: dict[str, np.ndarray]) -> Any:
    """Inverse of :func:`split`."""
    if isinstance(meta, dict):
        if set(meta) == {"__array__"}:
            try:
                return arrays[meta["__array__"]]
            except KeyError:
                raise ModelFormatError(f"model file lacks the array {meta['__array__']!r}") from None
        return {k: join(v, arrays) for k, v in meta.items()}
    if isinstance(meta, list):
        return [join(v, arrays) for v in meta]
    return meta


def dumps(tree: dict[str, Any]) -> bytes:
    """Serialise a nested dict of arrays and JSON values to npz bytes."""
    meta, arrays = split(tree)
    try:
        # the tree as a reader will parse it (JSON turns tuples into lists, keys into strings)
        meta = json.loads(json.dumps(meta, allow_nan=False))
    except ValueError as exc:
        raise ModelFormatError(f"model holds a non-finite value: {exc}") from None
    header = {"format": FORMAT, "version": VERSION, "sha256": _digest(arrays, meta), "tree": meta}
    text = json.dumps(header, allow_nan=False)
    buf = io.BytesIO()
    np.savez_compressed(buf, __meta__=np.frombuffer(text.encode(), dtype=np.uint8), **arrays)
    return buf.getvalue()


def loads(data: bytes) -> dict[str, Any]:
    """Parse npz bytes written by :func:`dumps`.

    Raises
    ------
    ModelFormatError : not a model file, another version, truncated or tampered.  The message
        never passes on numpy's own (which suggests unpickling: a model never holds pickled data).
    """
    if not data.startswith(b"PK\x03\x04"):  # an npz is a zip file: text, JSON, a bare .npy are not models
        raise ModelFormatError("not a planshift model (not an .npz file; models are written by planshift learn --out)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError):
        raise ModelFormatError("not a readable planshift model (the .npz file is truncated or corrupt)") from None
    except (OSError, ValueError, KeyError):
        raise ModelFormatError("not a planshift model (the .npz holds arrays a model never has)") from None
    raw = arrays.pop("__meta__", None)
    if raw is None:
        if {"theta", "y", "episode"} <= set(arrays):
            raise ModelFormatError("not a planshift model but a babbling log: learn from it with planshift learn --log")
        raise ModelFormatError("not a planshift model file (no header)")
    try:
        header = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ModelFormatError("model header is not valid JSON") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ModelFormatError("not a planshift model file")
    version = header.get("version")
    if isinstance(version, bool) or version not in READABLE:
        raise ModelFormatError(f"model format version {version!r} is not supported (this planshift reads "
                               f"{', '.join(map(str, READABLE))})")
    if not isinstance(header.get("tree"), dict):
        raise ModelFormatError("model header has no tree of values")
    if header.get("sha256") != _digest(arrays, header["tree"], version=version):
        raise ModelFormatError("model file checksum mismatch: the file was modified or damaged")
    return join(header["tree"], arrays)
