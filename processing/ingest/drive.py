"""What an upload holds: a drive folder, a zip or tar of one, or single files.

Archives are checked before anything is unpacked (absolute paths, ``..``, links, devices,
member count, total size, compression ratio) and then unpacked with the sizes enforced
while writing, since an archive can lie about its members' sizes. Every file found is
classified: a raw CAN log (BLF, or another python-can format by extension), a DIO real-time
table (``MMDDhhmm.TXT``), or something the DIO did not write, which is listed as ignored.
"""

from __future__ import annotations

import lzma
import re
import stat
import tarfile
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from processing.errors import BadInput

#: python-can log formats read besides BLF (by extension, lower case).
CAN_LOG_EXTENSIONS = {".blf", ".asc", ".trc", ".log", ".csv", ".mf4"}
DIO_NAME = re.compile(r"^(\d{2})(\d{2})(\d{2})(\d{2})$")
#: Folders a drive carries that the DIO did not write.
SYSTEM_FOLDERS = {"system volume information", "$recycle.bin", ".trashes", ".spotlight-v100",
                  ".fseventsd", "__macosx"}


class InputError(BadInput):
    """The upload cannot be read as a drive; the message names the file and the reason."""


@dataclass(frozen=True)
class ArchiveLimits:
    """Limits an archive must respect before and while it is unpacked."""

    max_members: int = 10_000
    max_total_bytes: int = 16 * 1024**3  # a DIO drive holds up to 8 GB
    max_member_bytes: int = 4 * 1024**3
    max_ratio: float = 200.0  # BLF is already zlib-compressed; TXT packs ~10x
    ratio_floor_bytes: int = 1024**2  # small members may have any ratio


@dataclass
class DriveFile:
    """One file of the drive and what it is."""

    path: Path
    relative: str
    kind: str  # "raw", "table", "ignored"
    fmt: str = ""
    base: str = ""  # MMDDhhmm for DIO-named files
    note: str = ""


@dataclass
class DriveContents:
    """Every file of an input, classified; ``workdir`` is a temporary copy when unpacked."""

    source: str
    files: list[DriveFile] = field(default_factory=list)
    workdir: tempfile.TemporaryDirectory | None = None

    @property
    def raw(self) -> list[DriveFile]:
        return [f for f in self.files if f.kind == "raw"]

    @property
    def tables(self) -> dict[str, DriveFile]:
        return {f.base: f for f in self.files if f.kind == "table"}

    @property
    def ignored(self) -> list[DriveFile]:
        return [f for f in self.files if f.kind == "ignored"]

    def close(self) -> None:
        if self.workdir is not None:
            self.workdir.cleanup()
            self.workdir = None


#: Longest member name component and path (FAT/exFAT and Linux both stop at 255 bytes).
MAX_NAME_BYTES, MAX_PATH_BYTES = 255, 1024


def _check_member_name(archive: str, name: str) -> str:
    """A safe relative POSIX path for an archive member, or InputError."""
    if "\x00" in name:
        raise InputError(f"{archive}: member {name!r} has a NUL byte in its name")
    posix = name.replace("\\", "/")
    if posix.startswith("/") or re.match(r"^[A-Za-z]:", posix):
        raise InputError(f"{archive}: member {name!r} has an absolute path")
    parts = PurePosixPath(posix).parts
    if ".." in parts:
        raise InputError(f"{archive}: member {name!r} climbs out of the archive ('..')")
    if any(len(p.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES for p in parts) or \
            len(posix.encode("utf-8", "surrogateescape")) > MAX_PATH_BYTES:
        raise InputError(f"{archive}: member {name[:80]!r}... has a name too long for a "
                         f"drive (over {MAX_NAME_BYTES} bytes a component or "
                         f"{MAX_PATH_BYTES} in all)")
    return str(PurePosixPath(*[p for p in parts if p not in ("", ".")])) if parts else ""


def _check_sizes(archive: str, sizes: list[tuple[str, int, int]], limits: ArchiveLimits):
    """Member count, total size and per-member ratio, from the archive's own directory."""
    if len(sizes) > limits.max_members:
        raise InputError(
            f"{archive}: {len(sizes)} members, more than the limit of {limits.max_members}")
    total = sum(s for _, s, _ in sizes)
    if total > limits.max_total_bytes:
        raise InputError(f"{archive}: unpacks to {total} bytes, over the limit of "
                         f"{limits.max_total_bytes} (decompression bomb?)")
    for name, size, packed in sizes:
        if size > limits.max_member_bytes:
            raise InputError(f"{archive}: member {name!r} unpacks to {size} bytes, over the "
                             f"per-file limit of {limits.max_member_bytes}")
        if size > limits.ratio_floor_bytes and size > limits.max_ratio * max(packed, 1):
            raise InputError(f"{archive}: member {name!r} expands {size / max(packed, 1):.0f}x "
                             f"(limit {limits.max_ratio:.0f}x): decompression bomb")


def _copy_limited(src, dst: Path, limit: int, archive: str, name: str) -> None:
    """Stream a member to disk, refusing to write more than it declared."""
    written = 0
    with open(dst, "wb") as out:
        while True:
            chunk = src.read(1 << 20)
            if not chunk:
                break
            written += len(chunk)
            if written > limit:
                raise InputError(f"{archive}: member {name!r} is larger than its header says "
                                 "(decompression bomb?)")
            out.write(chunk)


def unpack_zip(path: Path, dest: Path, limits: ArchiveLimits) -> None:
    """Validate then unpack a zip archive into ``dest``."""
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile as exc:
        raise InputError(f"{path.name}: not a readable zip archive ({exc})") from exc
    with zf:
        infos = zf.infolist()
        sizes = []
        for info in infos:
            if not info.filename:
                raise InputError(f"{path.name}: a member has an empty name")
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise InputError(f"{path.name}: member {info.filename!r} is a symbolic link")
            _check_member_name(path.name, info.filename)
            sizes.append((info.filename, info.file_size, info.compress_size))
        _check_sizes(path.name, sizes, limits)
        for info in infos:
            rel = _check_member_name(path.name, info.filename)
            if info.is_dir() or not rel:
                continue
            target = dest / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                with zf.open(info) as src:
                    _copy_limited(src, target, info.file_size, path.name, info.filename)
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
                raise InputError(f"{path.name}: member {info.filename!r} is corrupt ({exc})") \
                    from exc


#: What reading a corrupt tar raises (its gzip, bzip2 or xz layer included).
TAR_READ_ERRORS = (tarfile.TarError, EOFError, OSError, zlib.error, lzma.LZMAError)


def unpack_tar(path: Path, dest: Path, limits: ArchiveLimits) -> None:
    """Validate then unpack a tar (optionally compressed) archive into ``dest``."""
    try:
        tf = tarfile.open(path, "r:*")
    except TAR_READ_ERRORS as exc:
        raise InputError(f"{path.name}: not a readable tar archive ({exc})") from exc
    with tf:
        try:
            members = tf.getmembers()
        except TAR_READ_ERRORS as exc:
            raise InputError(f"{path.name}: tar archive is corrupt or truncated ({exc})") \
                from exc
        sizes = []
        packed_total = path.stat().st_size
        for m in members:
            if m.issym() or m.islnk():
                raise InputError(f"{path.name}: member {m.name!r} is a link")
            if m.isdev() or m.isfifo():
                raise InputError(f"{path.name}: member {m.name!r} is a device or pipe")
            _check_member_name(path.name, m.name)
            if m.isfile():
                sizes.append((m.name, m.size, m.size))
        _check_sizes(path.name, sizes, limits)
        total = sum(s for _, s, _ in sizes)
        if total > limits.ratio_floor_bytes and total > limits.max_ratio * packed_total:
            raise InputError(f"{path.name}: expands {total / packed_total:.0f}x "
                             f"(limit {limits.max_ratio:.0f}x): decompression bomb")
        for m in members:
            rel = _check_member_name(path.name, m.name)
            if not m.isfile() or not rel:
                continue
            target = dest / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            src = tf.extractfile(m)
            if src is None:
                continue
            try:
                _copy_limited(src, target, m.size, path.name, m.name)
            except TAR_READ_ERRORS as exc:
                raise InputError(f"{path.name}: member {m.name!r} is corrupt ({exc})") from exc


def classify(path: Path, relative: str) -> DriveFile:
    """Decide what one file of a drive is."""
    parts = [p.lower() for p in PurePosixPath(relative).parts]
    if any(p in SYSTEM_FOLDERS for p in parts[:-1]):
        return DriveFile(path, relative, "ignored", note="system folder, not written by the DIO")
    if path.is_symlink():
        return DriveFile(path, relative, "ignored", note="symbolic link, not followed")
    stem, suffix = path.stem, path.suffix.lower()
    dio = bool(DIO_NAME.match(stem))
    if suffix == ".txt" and dio:
        return DriveFile(path, relative, "table", fmt="txt", base=stem)
    if suffix in CAN_LOG_EXTENSIONS:
        return DriveFile(path, relative, "raw", fmt=suffix[1:], base=stem if dio else "")
    return DriveFile(path, relative, "ignored", note="not a DIO file (unknown name or type)")


def _sniff_archive(path: Path) -> str | None:
    """'zip', 'tar' or None, from the first bytes (not the extension)."""
    if zipfile.is_zipfile(path):
        return "zip"
    try:
        if tarfile.is_tarfile(path):
            return "tar"
    except TAR_READ_ERRORS:
        return None
    return None


def _walk(root: Path) -> list[tuple[Path, str]]:
    """Regular files under a folder (links are listed, never followed)."""
    out = []
    for p in sorted(root.rglob("*")):
        if p.is_symlink() or p.is_file():
            out.append((p, p.relative_to(root).as_posix()))
    return out


def open_input(paths: list[str | Path] | str | Path,
               limits: ArchiveLimits | None = None) -> DriveContents:
    """Classify every file of an input; archives are checked and unpacked to a temp dir."""
    limits = limits or ArchiveLimits()
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    contents = DriveContents(source=", ".join(str(p) for p in paths))
    for p in paths:
        if not p.exists() and not p.is_symlink():
            raise InputError(f"{p}: no such file or folder")
        if p.is_dir():
            contents.files.extend(classify(f, rel) for f, rel in _walk(p))
            continue
        kind = _sniff_archive(p) if p.suffix.lower() not in CAN_LOG_EXTENSIONS else None
        if kind is None:
            contents.files.append(classify(p, p.name))
            continue
        if contents.workdir is None:
            contents.workdir = tempfile.TemporaryDirectory(prefix="flightmet-unpack-")
        dest = Path(contents.workdir.name) / f"{len(contents.files):04d}_{p.stem}"
        dest.mkdir()
        try:
            (unpack_zip if kind == "zip" else unpack_tar)(p, dest, limits)
        except InputError:
            contents.close()
            raise
        contents.files.extend(classify(f, rel) for f, rel in _walk(dest))
    return contents


