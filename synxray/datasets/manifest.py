"""Dataset files on disk: atomic writes, checksums, the manifest and ``verify``.

Layout of a dataset folder ``DIR``::

    DIR/dataset.json     header: format, recipe, config, sources, counts,
                         sha256 of the manifest; written last (marks complete)
    DIR/manifest.jsonl   one JSON object per sample, in plan order
    DIR/train/...        PNG files named in the manifest
    DIR/test/...
    DIR/.work/           while building: plan, fitted volumes, one manifest
                         part per finished task; removed when complete

Every file is written through :mod:`synxray._shared.atomic` (temporary name in its
folder, ``fsync``, ``os.replace``), so a killed run leaves whole files or none
(temporary ``*.part`` files are swept at the next run).
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path, PurePosixPath

import numpy as np

from synxray._shared import atomic

__all__ = [
    "FORMAT",
    "write_bytes_atomic",
    "write_json_atomic",
    "png_bytes",
    "write_png",
    "sha256_file",
    "sha256_bytes",
    "dumps_record",
    "read_manifest",
    "read_header",
    "verify_dataset",
    "TMP_SUFFIX",
]

#: Format tag in ``dataset.json``.
FORMAT = "synxray-dataset/1"
#: Suffix of temporary files (never a final name).
TMP_SUFFIX = atomic.TMP_SUFFIX


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`synxray._shared.atomic.write_bytes`)."""
    atomic.write_bytes(path, data)


def dumps_record(obj) -> str:
    """One canonical JSON line (sorted keys, no spaces): equal objects give equal bytes."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def write_json_atomic(path, obj) -> None:
    """Write ``obj`` as indented, key-sorted JSON, atomically."""
    atomic.write_json(path, obj, indent=1, sort_keys=True)


def png_bytes(img8: np.ndarray) -> bytes:
    """PNG encoding of a 2-D ``uint8`` image (deterministic: same pixels, same bytes)."""
    from PIL import Image

    img8 = np.asarray(img8)
    if img8.ndim != 2 or img8.dtype != np.uint8:
        raise ValueError(f"png_bytes expects a 2-D uint8 image, got shape {img8.shape} dtype {img8.dtype}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img8)).save(buf, format="PNG")
    return buf.getvalue()


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of bytes."""
    return hashlib.sha256(data).hexdigest()


def write_png(path, img8: np.ndarray, *, durable: bool = True) -> str:
    """Write ``img8`` as PNG atomically; returns the sha256 of the bytes written.

    ``durable=False``: no ``fsync`` (call :func:`synxray._shared.atomic.sync_files` for the batch).
    """
    data = png_bytes(img8)
    atomic.write_bytes(path, data, durable=durable)
    return sha256_bytes(data)


def sha256_file(path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def read_header(root) -> dict:
    """``dataset.json`` of a finished dataset.

    Raises
    ------
    ValueError
        If ``root`` holds no finished dataset.
    """
    root = Path(root)
    head = root / "dataset.json"
    if not head.is_file():
        hint = " (a build is unfinished: rerun the same command to resume)" if (root / ".work").is_dir() else ""
        raise ValueError(f"{str(root)!r} holds no finished synxray dataset: dataset.json is missing{hint}")
    try:
        header = json.loads(head.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{str(head)!r} is not valid JSON ({exc})") from None
    if header.get("format") != FORMAT:
        raise ValueError(f"{str(head)!r} has format {header.get('format')!r}, expected {FORMAT!r}")
    return header


def contained_path(root, rel, what: str = "manifest") -> Path:
    """``root / rel`` for a path a manifest names, refused unless it stays inside ``root``.

    A dataset's files are relative POSIX paths under its folder: an absolute
    path, a drive, a backslash, a ``..`` part or a symbolic link leading out
    of the folder would make a manifest choose which files on the machine
    are read.
    """
    if not isinstance(rel, str) or not rel or "\x00" in rel:
        raise ValueError(f"{what} names a file as {json.dumps(rel)[:60]}; file names must be non-empty text")
    pure = PurePosixPath(rel)
    if pure.is_absolute() or "\\" in rel or ":" in pure.parts[0] or ".." in pure.parts:
        raise ValueError(
            f"{what} names {rel!r}, outside the dataset folder; a dataset's files are relative paths "
            "inside it (no '/' at the start, no '..')"
        )
    root = Path(root)
    path = root / pure
    try:
        inside = path.resolve().is_relative_to(root.resolve())
    except (OSError, RuntimeError):
        inside = False
    if not inside:
        raise ValueError(f"{what} names {rel!r}, which leads outside the dataset folder (a link?); refused")
    return path


def read_manifest(root) -> list[dict]:
    """The records of ``root/manifest.jsonl``, in order; every file path checked by :func:`contained_path`."""
    path = Path(root) / "manifest.jsonl"
    if not path.is_file():
        raise ValueError(f"{str(root)!r} has no manifest.jsonl")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise ValueError(f"{str(path)!r} line {n} is not valid JSON ({exc})") from None
        files = rec.get("files", {}) if isinstance(rec, dict) else None
        if not isinstance(files, dict):
            raise ValueError(f"{str(path)!r} line {n} is not a record with a 'files' object")
        for rel in files.values():
            contained_path(root, rel, f"{path.name} line {n}")
        out.append(rec)
    return out


def verify_dataset(root, *, check_images: bool = True) -> list[str]:
    """Check a dataset folder against its manifest.

    Checks: the header's manifest sha256 and sample counts; every file a
    record names exists, has the recorded sha256 and (``check_images``)
    decodes as a PNG of the recorded size; no file is named twice; no PNG in
    the folder is missing from the manifest; no temporary file is left.

    Returns
    -------
    list of str
        One line per problem; empty when the dataset is intact.
    """
    root = Path(root)
    header = read_header(root)
    problems = []
    mpath = root / "manifest.jsonl"
    if not mpath.is_file():
        return ["manifest.jsonl is missing"]
    if sha256_file(mpath) != header.get("manifest_sha256"):
        problems.append("manifest.jsonl does not match the sha256 recorded in dataset.json")
    records = read_manifest(root)
    counts = {}
    for r in records:
        counts[r.get("split")] = counts.get(r.get("split"), 0) + 1
    want = header.get("counts", {}).get("records", {})
    if counts != want:
        problems.append(f"record counts {counts} differ from dataset.json {want}")
    named = set()
    for r in records:
        files, sums = r.get("files", {}), r.get("sha256", {})
        for key, rel in files.items():
            if rel in named:
                problems.append(f"{rel}: named by more than one record")
            named.add(rel)
            p = root / rel
            if not p.is_file():
                problems.append(f"{rel}: missing")
                continue
            if sha256_file(p) != sums.get(key):
                problems.append(f"{rel}: sha256 differs from the manifest")
                continue
            if check_images and p.suffix == ".png":  # other files (pose JSON, .npy) are checked by sha256 only
                size = r.get("sizes", {}).get(key)
                try:
                    from PIL import Image

                    with Image.open(p) as im:
                        im.load()
                        got = [im.height, im.width]
                except (OSError, Image.DecompressionBombError) as exc:
                    problems.append(f"{rel}: does not decode as an image ({exc})")
                    continue
                if size is not None and list(size) != got:
                    problems.append(f"{rel}: size {got} differs from the manifest {list(size)}")
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith(".work"):
            continue
        if p.name.endswith(TMP_SUFFIX):
            problems.append(f"{rel}: temporary file left behind")
        elif p.suffix == ".png" and rel not in named:
            problems.append(f"{rel}: not in the manifest")
    return problems
