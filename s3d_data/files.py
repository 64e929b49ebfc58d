"""General I/O and provenance for both packages.

- Atomic writes, one mechanism (:func:`atomic_file`): a temporary file
  beside the target, synced and renamed into place, so a reader never sees a
  half-written file under its final name; bytes, text, npz and PNG on top of
  it, and torch checkpoints through the file object it yields.
- :func:`staged_dir`: a whole output folder written under a hidden name and
  moved into place at the end (all of it or nothing).
- :func:`file_sha256`, :func:`package_versions`, :func:`cpu_model`,
  :func:`machine_line`: what a manifest, a run or a report records about
  where it was made.
- :func:`resolve_device`: ``--device auto|cpu|cuda`` as a torch device.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import platform
import shutil
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
from PIL import Image


class DeviceError(ValueError):
    """A ``--device`` that cannot be used here; the message says what to use."""


# --------------------------------------------------------------------------- atomic writes

def fsync_dir(path):
    """Sync a folder's entry list (a rename into it is then durable)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_file(path):
    """A binary file whose content appears at ``path`` only when the block
    completes: written to ``.<name>.tmp-<pid>`` beside it, synced and
    renamed (parent folders are created; an error leaves no temporary file
    and the old ``path``, if any, untouched)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)


def atomic_write_bytes(path, data: bytes):
    """Write ``data`` to ``path`` atomically (:func:`atomic_file`)."""
    with atomic_file(path) as f:
        f.write(data)


def atomic_write_text(path, text: str):
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode())


def npz_bytes(**arrays) -> bytes:
    """``np.savez_compressed`` of ``arrays`` as bytes."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def atomic_write_npz(path, **arrays):
    """Write arrays as a compressed ``.npz`` atomically."""
    atomic_write_bytes(path, npz_bytes(**arrays))


def png_bytes(image, compress_level: int = 6) -> bytes:
    """PNG bytes of a PIL image or an (H, W) / (H, W, 3) uint8 array."""
    if not isinstance(image, Image.Image):
        image = Image.fromarray(np.ascontiguousarray(image))
    buf = io.BytesIO()
    image.save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()


def atomic_write_png(path, image):
    """Write a PIL image or uint8 array as PNG atomically; returns ``path``."""
    atomic_write_bytes(path, png_bytes(image))
    return Path(path)


def _merge_into(stage: Path, out_dir: Path):
    if not out_dir.exists():
        os.rename(stage, out_dir)
        return
    for entry in sorted(stage.iterdir()):
        target = out_dir / entry.name
        if entry.is_dir() and target.is_dir():
            _merge_into(entry, target)
        else:
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(entry, target)


@contextlib.contextmanager
def staged_dir(out_dir):
    """A hidden folder beside ``out_dir`` to write a whole output into;
    when the block completes its files are moved into ``out_dir`` (renamed
    whole if ``out_dir`` does not exist, else merged in: files replaced,
    sub-folders merged), and on an error it is removed, so ``out_dir`` never
    holds a mix of old and new files of one interrupted write."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    try:
        yield stage
        _merge_into(stage, out_dir)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)


def file_sha256(path) -> str:
    """sha256 (hex) of a file's bytes, read in blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------- provenance

def package_versions(names) -> dict:
    """{"python": version, name: installed version or None, ...} of the
    distributions ``names``, in that order."""
    out = {"python": platform.python_version()}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = None
    return out


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_line() -> str:
    """One line naming this machine for reports and benchmarks: CPU model
    and cores, and, where this process uses torch, its version and GPU."""
    text = f"{cpu_model()}, {os.cpu_count()} cores"
    torch = sys.modules.get("torch")  # named only where it is loaded: never load it here
    if torch is not None:
        text += f", torch {torch.__version__}"
        if torch.cuda.is_available():
            text += f", GPU {torch.cuda.get_device_name(0)}"
    return text


def resolve_device(name: str = "auto", local_rank: int | None = None):
    """The torch device of ``--device``: ``auto`` (CUDA where available),
    ``cpu`` or ``cuda`` (device ``local_rank`` of a distributed run, made
    current; None: the default CUDA device).  :class:`DeviceError` for CUDA
    where there is none, or an unknown name."""
    import torch  # here, not at the top: s3d-data commands never load torch
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            built = torch.version.cuda
            raise DeviceError("--device cuda: no CUDA device is available"
                              + (f" (torch {torch.__version__} is built with CUDA {built})" if built
                                 else f" (torch {torch.__version__} is a CPU-only build)")
                              + "; use --device cpu")
        if local_rank is None:
            return torch.device("cuda")
        torch.cuda.set_device(local_rank)
        return torch.device(f"cuda:{local_rank}")
    raise DeviceError(f"unknown device {name!r}; choose cpu, cuda or auto")
