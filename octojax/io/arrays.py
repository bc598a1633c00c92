"""Named arrays in ``.npz`` archives, written byte-deterministically.

:func:`write_npz` produces the same bytes for the same arrays (fixed timestamps and
attributes, sorted keys), so results can be compared or hashed; files load with ``np.load``.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from octojax.errors import InputError

_DATE_TIME = (1980, 1, 1, 0, 0, 0)
_EXTERNAL_ATTR = 0o100644 << 16  # regular file, rw-r--r--


def write_npz(path: str | Path, **arrays: np.ndarray) -> Path:
    """Write arrays to a compressed ``.npz`` archive, byte-identical for identical input.

    Like ``np.savez_compressed`` (members ``{name}.npy``, deflated) but with fixed member
    timestamps and attributes and keys in sorted order. Object arrays are refused.

    Parameters
    ----------
    path : str or Path
        Output file, written as given (no suffix is added). Parent folders are created.
    **arrays : array_like
        Arrays by name.

    Returns
    -------
    Path
        The written file.
    """
    path = Path(path)
    if not arrays:
        raise InputError(f"{path}: write_npz needs at least one array.")
    members = []
    for name in sorted(arrays):
        arr = np.asanyarray(arrays[name])
        if arr.dtype.hasobject:
            raise InputError(
                f"{path}: array {name!r} has dtype {arr.dtype}, which needs pickling; convert it "
                "to a numeric, bool or string dtype."
            )
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
        members.append((name, buf.getvalue()))
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            info = zipfile.ZipInfo(name + ".npy", date_time=_DATE_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.create_system = 3  # same bytes whichever OS writes the file
            info.external_attr = _EXTERNAL_ATTR
            zf.writestr(info, data)
    return path


def read_npz(path: str | Path, required: Iterable[str] = ()) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz`` archive (no pickles).

    Parameters
    ----------
    path : str or Path
        The archive.
    required : iterable of str
        Keys that must be present.

    Returns
    -------
    dict of str to ndarray
        Arrays by name.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found.")
    with path.open("rb") as fh:
        magic = fh.read(6)
    if not magic.startswith(b"PK") and magic != b"\x93NUMPY":  # a zip, or a lone .npy
        raise InputError(f"{path}: not an .npz archive (the zip of arrays np.savez writes); "
                         "give the .npz file.")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: not a readable .npz archive ({exc}).") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise InputError(f"{path}: not an .npz archive (a single .npy array?); use np.load.")
    try:
        out = {name: data[name] for name in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: an array could not be read ({exc}).") from None
    finally:
        data.close()
    if isinstance(required, str):
        required = (required,)
    missing = [k for k in required if k not in out]
    if missing:
        raise InputError(
            f"{path}: missing required array(s) {', '.join(map(repr, missing))}; it has "
            f"{', '.join(map(repr, sorted(out))) or 'none'}."
        )
    return out


def json_text(obj, indent: int | None = 2) -> str:
    """``obj`` as strict JSON text: NaN and ±inf (a failed view's metric, a camera without
    markers) become null, which every JSON reader takes (Python's NaN is not JSON: jq and
    browsers refuse it). Numpy scalars and arrays become numbers and lists."""
    def plain(x):
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [plain(v) for v in x]
        if isinstance(x, np.ndarray):
            return plain(x.tolist())
        if isinstance(x, np.generic):
            x = x.item()
        if isinstance(x, float) and not np.isfinite(x):
            return None
        return x

    return json.dumps(plain(obj), indent=indent, allow_nan=False)
